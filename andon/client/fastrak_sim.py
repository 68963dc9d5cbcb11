"""A Polhemus FASTRAK simulator speaking the RS-232 protocol on a pseudo-terminal.

`FastrakSimulator` opens a pty pair (`os.openpty`), keeps the master side and answers on
it like a FASTRAK: single-key commands (``P C c F f U u S W D d ^K ^Q ^S ^Y``),
CR-terminated station commands (``l O H R b e x v``) with their readbacks (``O<n>``,
``H<n>``, ``l<n>``), the 55-byte ``S`` status record, command error records for anything
else, and data records in ASCII or binary for each enabled station, streamed at 120 Hz
shared among the stations (continuous) or one cycle per ``P`` (polled). The driver opens the
slave side by path like any serial port: ``FastrakTracker(FastrakConfig(sim.port))``.

Unplug and replug (how the tests exercise the driver's reconnect path): give the
simulator a `link` path; the port is then a symbolic link to the current slave device.
`unplug()` closes the master (the driver's next read fails with an I/O error, as when a
USB adapter is pulled) and removes the link (re-opening fails). `replug()` opens a new pty
and points the link at it atomically, so a driver that retries the same path finds the
"device" again. The unit's state (units, format, lists) survives an unplug, as a cable
pull would leave it; the driver re-initialises anyway.

Fault injection: `inject_garbage(data)` writes bytes between two records (before the next
cycle), `drop_byte()` removes one byte from the next record, `set_status(station, 'x')`
puts a BIT letter in the records, `mute()` stops records (for time-outs).

Record: every data record written is logged in `sent` (`SentRecord`: values before
rounding and the exact bytes); every command received in `commands` (single-key commands
as one byte, station commands without their CR).

Without a pty: `encode_record` builds the bytes of one record, e.g. to write into a
``loop://`` port opened by a driver with `initialise=False` (pyserial's loop handler echoes
writes back to reads).

What the simulator cannot tell: how a real unit answers readbacks while in binary mode
(here: ASCII), the exact layout of error records, whether the unit keeps q0 ≥ 0 (here: it
does), the stylus item. See docs/tracker.md.
"""

from __future__ import annotations

import errno
import math
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
#: motion(station, t) → (position in inches, (azimuth, elevation, roll) in degrees) of the
#: receiver in the transmitter frame at simulated time t (seconds).
Motion = Callable[[int, float], tuple[Vec3, Vec3]]

SINGLE_KEY = b"PCcFfUuSWDd\x0b\x11\x13\x19"
SUPPORTED_ITEMS = (0, 1, 2, 4, 11)
TOTAL_RATE_HZ = 120.0  # shared among the active stations (sheet §1.1)
_MAX_PENDING = 2048  # output bytes held before cycles are discarded, like the real unit


def default_motion(station: int, t: float) -> tuple[Vec3, Vec3]:
    """A smooth path covering all signs and most of the angle ranges (inches, degrees)."""
    ph = 0.7 * station
    pos = (
        12.0 + 6.0 * math.sin(0.9 * t + ph),
        -4.0 + 5.0 * math.cos(0.7 * t + ph),
        10.0 + 3.0 * math.sin(1.3 * t + ph),
    )
    eul = (
        170.0 * math.sin(0.25 * t + ph),
        85.0 * math.sin(0.31 * t + ph),
        175.0 * math.sin(0.2 * t + ph),
    )
    return pos, eul


def fastrak_quaternion(azimuth: float, elevation: float, roll: float) -> Quat:
    """q0..q3 of R = Rz(az)·Ry(el)·Rx(roll) by the sheet's half-angle formula (§5.2),
    with q0 ≥ 0; written out independently of `andon.engine.geometry` on purpose."""
    a, e, r = (math.radians(v) / 2.0 for v in (azimuth, elevation, roll))
    ca, sa, ce, se, cr, sr = (
        math.cos(a),
        math.sin(a),
        math.cos(e),
        math.sin(e),
        math.cos(r),
        math.sin(r),
    )
    q = (
        ca * ce * cr + sa * se * sr,
        ca * ce * sr - sa * se * cr,
        ca * se * cr + sa * ce * sr,
        sa * ce * cr - ca * se * sr,
    )
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def _ascii(values: Iterable[float], decimals: int) -> bytes:
    out = b""
    for v in values:
        text = f"{v:7.{decimals}f}"
        if len(text) != 7:
            raise ValueError(f"expected a value that fits 7 characters, got {v}")
        out += text.encode()
    return out


def encode_record(
    station: int,
    items: Iterable[int],
    *,
    binary: bool,
    position: Vec3,
    euler: Vec3,
    status: str = " ",
) -> bytes:
    """Bytes of one data record: header ``'0'``, station, status, then the items
    (position in the units wanted, Euler in degrees; item 11 derived from the Euler
    angles). ASCII numbers are printf-style right-justified 7-character fields as in the
    real log of sheet §4.4; binary numbers float32 little-endian."""
    out = b"0" + str(station).encode() + status.encode()
    quat = fastrak_quaternion(*euler)
    for item in items:
        if item == 0:
            out += b" "
        elif item == 1:
            out += b"\r\n"
        elif item in (2, 4, 11):
            vals = {2: position, 4: euler, 11: quat}[item]
            if binary:
                out += struct.pack(f"<{len(vals)}f", *vals)
            else:
                out += _ascii(vals, 4 if item == 11 else 2)
        else:
            raise ValueError(f"expected items from {SUPPORTED_ITEMS}, got {item}")
    return out


@dataclass(frozen=True)
class SentRecord:
    """A data record as written: values before rounding (position in the record's units),
    the exact bytes written (`data`), `intact` False when a byte was dropped."""

    station: int
    cycle: int
    status: str
    position: Vec3
    euler: Vec3
    quaternion: Quat
    units: str
    binary: bool
    data: bytes
    intact: bool = True


@dataclass
class SimState:
    """The unit's settings (what ``^K`` would save)."""

    binary: bool = False
    centimetres: bool = False
    continuous: bool = False
    compensation: bool = False
    items: dict[int, tuple[int, ...]] = field(
        default_factory=lambda: {n: (2, 4, 1) for n in range(1, 5)}
    )
    hemisphere: dict[int, Vec3] = field(
        default_factory=lambda: {n: (1.0, 0.0, 0.0) for n in range(1, 5)}
    )
    enabled: dict[int, bool] = field(default_factory=lambda: {n: True for n in range(1, 5)})

    def copy(self) -> SimState:
        return replace(
            self,
            items=dict(self.items),
            hemisphere=dict(self.hemisphere),
            enabled=dict(self.enabled),
        )


class FastrakSimulator:
    """A simulated FASTRAK on a pty. Use as a context manager (starts and joins its thread).

    link : optional path of a symlink to the slave device (needed for unplug/replug).
    receivers : stations with a receiver plugged in (only these can be enabled).
    state : power-up settings (default: factory, ASCII, polled, inches, list 2,4,1).
    motion : receiver path, see `Motion`.
    rate_hz : total record rate shared among enabled stations (120 Hz on the real unit).
    reset_delay_s : time after ^Y during which input is ignored (the LED blinks).
    """

    def __init__(
        self,
        link: str | os.PathLike[str] | None = None,
        *,
        receivers: Iterable[int] = (1,),
        state: SimState | None = None,
        motion: Motion = default_motion,
        rate_hz: float = TOTAL_RATE_HZ,
        reset_delay_s: float = 0.0,
    ) -> None:
        self.link = Path(link) if link is not None else None
        self.receivers = tuple(sorted(set(receivers)))
        self.motion = motion
        self.rate_hz = rate_hz
        self.reset_delay_s = reset_delay_s
        self._saved = (state or SimState()).copy()
        for n in range(1, 5):
            self._saved.enabled[n] = self._saved.enabled[n] and n in self.receivers
        self.state = self._saved.copy()
        self.commands: list[bytes] = []
        self.sent: list[SentRecord] = []
        self.connections = 0  # times a pty was (re)created
        self._lock = threading.Condition()
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._requests: list[tuple[str, threading.Event]] = []
        self._inbuf = bytearray()
        self._out = bytearray()
        self._garbage: list[bytes] = []
        self._drop: tuple[int | None, int | None] | None = None
        self._status: dict[int, str] = {}
        self._muted = False
        self._suspended = False
        self._busy_until = 0.0
        self._cycle = 0
        self._next_cycle = 0.0
        self._pending_poll = 0

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def port(self) -> str:
        """What to give the driver: the link path if any, else the slave device name."""
        return str(self.link) if self.link is not None else self._slave_name

    def __enter__(self) -> FastrakSimulator:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def start(self) -> None:
        """Create the pty (and link) and start answering."""
        self._plug()
        self._thread = threading.Thread(target=self._run, name="fastrak-sim", daemon=False)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread, close the pty, remove the link. Safe to call twice."""
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self._unplug()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline until the driver configures it
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        self._inbuf.clear()
        self._out.clear()
        self.connections += 1
        if self.link is not None:
            tmp = self.link.with_name(self.link.name + ".new")
            if tmp.is_symlink() or tmp.exists():
                tmp.unlink()
            os.symlink(self._slave_name, tmp)
            os.replace(tmp, self.link)

    def _unplug(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()

    def _request(self, what: str, timeout: float = 2.0) -> None:
        done = threading.Event()
        with self._lock:
            self._requests.append((what, done))
        self._wake()
        if not done.wait(timeout):
            raise TimeoutError(f"simulator did not {what} within {timeout} s")

    def unplug(self) -> None:
        """Close the master (the driver's reads fail) and remove the link."""
        self._request("unplug")

    def replug(self) -> None:
        """Open a new pty and point the link at it (the device comes back)."""
        self._request("replug")

    # -- fault injection ---------------------------------------------------------------------

    def inject_garbage(self, data: bytes) -> None:
        """Write `data` between two records: before the next cycle (or polled reply)."""
        with self._lock:
            self._garbage.append(bytes(data))

    def drop_byte(self, station: int | None = None, offset: int | None = None) -> None:
        """Remove one byte (at `offset`, default the middle) from the next record of
        `station` (default any station)."""
        with self._lock:
            self._drop = (station, offset)

    def set_status(self, station: int, status: str) -> None:
        """Records of `station` carry status character `status` (" " to clear)."""
        with self._lock:
            self._status[station] = status

    def mute(self, muted: bool = True) -> None:
        """Stop (or resume) writing data records; commands are still answered."""
        with self._lock:
            self._muted = muted

    # -- inspection --------------------------------------------------------------------------

    def command_log(self) -> list[bytes]:
        """Copy of the commands received so far."""
        with self._lock:
            return list(self.commands)

    def sent_records(self) -> list[SentRecord]:
        """Copy of the data records written so far."""
        with self._lock:
            return list(self.sent)

    def wait_until(self, predicate: Callable[[], bool], timeout: float = 5.0) -> bool:
        """Wait (bounded) until `predicate()` holds; it is evaluated under the lock after
        every command and record. Returns whether it held."""
        deadline = time.monotonic() + timeout
        with self._lock:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._lock.wait(min(left, 0.05))
            return True

    # -- the unit ----------------------------------------------------------------------------

    def _active(self) -> list[int]:
        return [n for n in range(1, 5) if self.state.enabled[n] and n in self.receivers]

    def _period(self) -> float:
        return max(len(self._active()), 1) / self.rate_hz

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._lock:
                requests, self._requests = self._requests, []
            for what, done in requests:
                if what == "unplug":
                    self._unplug()
                else:
                    if self._master is None:
                        self._plug()
                done.set()
            now = time.monotonic()
            streaming = self.state.continuous and not self._suspended
            timeout = max(0.0, self._next_cycle - now) if streaming else 0.05
            rlist = [self._wake_r] + ([self._master] if self._master is not None else [])
            wlist = [self._master] if self._master is not None and self._out else []
            try:
                readable, _, _ = select.select(rlist, wlist, [], min(timeout, 0.05))
            except (OSError, ValueError):
                continue
            if self._wake_r in readable:
                os.read(self._wake_r, 4096)
            if self._master is None:
                continue
            if self._master in readable:
                try:
                    data = os.read(self._master, 4096)
                except OSError as exc:
                    if exc.errno not in (errno.EIO, errno.EAGAIN):
                        raise
                    data = b""
                if data:
                    self._receive(data)
            now = time.monotonic()
            if self._pending_poll:
                self._pending_poll -= 1
                self._emit_cycle(now)
            if self.state.continuous and not self._suspended and now >= self._next_cycle:
                self._emit_cycle(now)
                self._next_cycle += self._period()
                if self._next_cycle < now:
                    self._next_cycle = now + self._period()
            self._flush()

    def _flush(self) -> None:
        if self._master is None or not self._out or self._suspended:
            return
        try:
            n = os.write(self._master, bytes(self._out))
        except BlockingIOError:
            return
        except OSError as exc:
            if exc.errno == errno.EIO:
                return
            raise
        del self._out[:n]

    def _reply(self, data: bytes) -> None:
        self._out += data

    def _emit_cycle(self, now: float) -> None:
        with self._lock:
            garbage, self._garbage = self._garbage, []
            muted = self._muted
        for g in garbage:
            self._out += g
        if muted:
            return
        if len(self._out) > _MAX_PENDING:
            return  # the real unit discards solutions it cannot transmit (sheet §1.1)
        t = self._cycle / self.rate_hz * max(len(self._active()), 1)
        self._cycle += 1
        st = self.state
        units = "cm" if st.centimetres else "in"
        for n in self._active():
            pos_in, euler = self.motion(n, t)
            pos = tuple(v * 2.54 for v in pos_in) if st.centimetres else pos_in
            position: Vec3 = (pos[0], pos[1], pos[2])
            with self._lock:
                status = self._status.get(n, " ")
                drop = self._drop
                if drop is not None and (drop[0] is None or drop[0] == n):
                    self._drop = None
                else:
                    drop = None
            data = encode_record(
                n, st.items[n], binary=st.binary, position=position, euler=euler, status=status
            )
            intact = True
            if drop is not None:
                at = len(data) // 2 if drop[1] is None else drop[1]
                data = data[:at] + data[at + 1 :]
                intact = False
            self._out += data
            rec = SentRecord(
                station=n,
                cycle=self._cycle - 1,
                status=status,
                position=position,
                euler=euler,
                quaternion=fastrak_quaternion(*euler),
                units=units,
                binary=st.binary,
                data=data,
                intact=intact,
            )
            with self._lock:
                self.sent.append(rec)
                self._lock.notify_all()

    def _log(self, cmd: bytes) -> None:
        with self._lock:
            self.commands.append(cmd)
            self._lock.notify_all()

    def _receive(self, data: bytes) -> None:
        if time.monotonic() < self._busy_until:
            return  # still re-initialising after ^Y
        buf = self._inbuf
        buf += data
        while buf:
            c = buf[0]
            if c in (0x0D, 0x0A):
                del buf[:1]
            elif c in SINGLE_KEY:
                del buf[:1]
                self._log(bytes([c]))
                self._single(c)
            else:
                end = buf.find(b"\r")
                if end == -1:
                    if len(buf) > 256:
                        self._log(bytes(buf))
                        self._error(bytes(buf), -5, 0, 0, 0)
                        buf.clear()
                    return
                cmd = bytes(buf[:end])
                del buf[: end + 1]
                self._log(cmd)
                self._station_command(cmd)

    def _single(self, c: int) -> None:
        st = self.state
        now = time.monotonic()
        if c == ord("P"):
            if not st.continuous:
                self._pending_poll += 1
        elif c == ord("C"):
            if not st.continuous:
                self._next_cycle = now
            st.continuous = True
        elif c == ord("c"):
            st.continuous = False
        elif c in (ord("F"), ord("f")):
            st.binary = c == ord("f")
        elif c in (ord("U"), ord("u")):
            st.centimetres = c == ord("u")
        elif c in (ord("D"), ord("d")):
            st.compensation = c == ord("D")
        elif c == ord("S"):
            self._reply(self.status_record())
        elif c == ord("W"):
            self.state = SimState()
            for n in range(1, 5):
                self.state.enabled[n] = n in self.receivers
        elif c == 0x0B:  # ^K: save as power-up state
            self._saved = st.copy()
        elif c == 0x13:  # ^S: suspend output
            self._suspended = True
        elif c == 0x11:  # ^Q: resume output
            self._suspended = False
        elif c == 0x19:  # ^Y: re-initialise as at power-up
            self.state = self._saved.copy()
            self._suspended = False
            self._out.clear()
            self._busy_until = now + self.reset_delay_s

    def status_record(self) -> bytes:
        """The 55-byte ``S`` record for the current state (sheet §4.7)."""
        st = self.state
        flags = 0x3F0 | st.binary | st.centimetres << 1 | st.compensation << 2
        flags |= st.continuous << 3
        sensor_map = sum(1 << (n - 1) for n in self.receivers)
        rec = (
            f"21S{flags:03X}    F3{sensor_map:X}  {'4.00':>6}{'ANDON FASTRAK SIMULATOR':<32}\r\n"
        ).encode()
        assert len(rec) == 55, len(rec)
        return rec

    def _error(self, cmd: bytes, code: int, pos: int, fld: int, station: int) -> None:
        text = cmd.decode("ascii", errors="replace")
        self._reply(
            f"2 E*ERROR* {text} *ERROR* EC {code} *PS {pos} *FL {fld} *ST {station}\r\n".encode()
        )

    def _station_command(self, cmd: bytes) -> None:
        text = cmd.decode("ascii", errors="replace")
        letter, rest = text[:1], text[1:]
        if letter not in "lOHRbexv":
            self._error(cmd, -99, 0, 0, 0)
            return
        args = rest.split(",") if rest else []
        if letter in "xv":
            return  # filters: accepted, no effect here
        if letter == "e":
            return  # stylus mode: accepted, no stylus simulated
        try:
            n = int(args[0])
        except (IndexError, ValueError):
            self._error(cmd, -1 if not args else -2, 1, 1, 0)
            return
        if not 1 <= n <= 4:
            self._error(cmd, -3, 1, 1, 0)
            return
        values = args[1:]
        st = self.state
        if letter in "Rb":
            return  # alignment reset / unboresight: the frame is the transmitter's anyway
        if letter == "l":
            if not values:
                flags = "".join("1" if st.enabled[k] else "0" for k in range(1, 5))
                self._reply(f"2{n}l{flags}\r\n".encode())
            elif values[0] in ("0", "1"):
                st.enabled[n] = values[0] == "1" and n in self.receivers
            else:
                self._error(cmd, -3, 2, 2, n - 1)
            return
        if letter == "O":
            if not values:
                self._reply(f"2{n}O".encode() + "".join(f"{i:2d}" for i in st.items[n]).encode())
                self._reply(b"\r\n")
                return
            try:
                items = tuple(int(v) for v in values)
            except ValueError:
                self._error(cmd, -2, 2, 2, n - 1)
                return
            if any(i not in SUPPORTED_ITEMS for i in items):
                self._error(cmd, -3, 2, 2, n - 1)
                return
            st.items[n] = items
            return
        # H
        if not values:
            h = st.hemisphere[n]
            self._reply(f"2{n}H".encode() + "".join(f"{v:7.3f}" for v in h).encode() + b"\r\n")
            return
        try:
            vec = tuple(float(v) for v in values)
        except ValueError:
            self._error(cmd, -2, 2, 2, n - 1)
            return
        if len(vec) != 3:
            self._error(cmd, -1, 2, 2, n - 1)
            return
        st.hemisphere[n] = (vec[0], vec[1], vec[2])
