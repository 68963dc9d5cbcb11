"""Polhemus FASTRAK driver over RS-232 with pyserial: port, initialisation, reader thread.

Ports are pyserial URLs or paths (`serial.serial_for_url`): ``/dev/ttyUSB0``, a
pseudo-terminal such as the simulator's (`andon.client.fastrak_sim`), ``loop://``,
``socket://host:port``. The link is 115200 baud 8N1 by default with no flow control at all:
the FASTRAK has no handshake lines and treats ^S/^Q as suspend/resume, so host XON/XOFF
must be off (sheet §0.1, §1.1).

`FastrakTracker` is a context manager: entering opens the port and runs the initialisation
sequence in the caller's thread (so a dead tracker fails fast), then starts one reader
thread (not a daemon) that frames the byte stream (`FastrakFramer`), delivers every event
to an optional callback and a bounded queue, reports silences longer than
`read_timeout_s` (`FastrakTimeout`), and on a port error (`FastrakDisconnected`: an
unplugged USB adapter, a closed pty) closes the port and re-opens it with exponential
back-off, re-initialising the unit, until it comes back (`FastrakConnected`). Leaving the
block stops continuous output (``c``), stops and joins the thread and closes the port.

Initialisation (sheet §3.6, with the deviations noted; every parameter is set explicitly
because a unit may power up in any ``^K``-saved state, sheet §3.1):

1. optional ``^Y`` (re-initialise as at power-up) and a wait of `reset_wait_s`;
2. ``c`` (stop continuous output), wait `settle_s`, flush the input;
3. ``F`` (ASCII: everything is configured and read back in ASCII, because how readbacks
   look in binary mode is unconfirmed, sheet §8.5; sent before the first ``S`` so that its
   reply is ASCII even if the unit powered up in binary);
4. ``S``: the unit must answer with a status record within `reply_timeout_s`; if it does
   not, ``^Y``, wait `reset_wait_s`, ``c``, ``F`` and ``S`` once more (Vrui, VRPN);
5. ``U`` (inches) or ``u`` (centimetres);
6. per station 1–4: enabled ones get ``l<n>,1``, ``R<n>`` and ``b<n>`` (reset alignment and
   boresight, so that the reference frame is the transmitter's, if `reset_alignment`),
   ``H<n>,hx,hy,hz`` (hemisphere) and ``O<n>,items``; the others ``l<n>,0``. Each
   parameterised command ends with a bare CR (a trailing LF is undocumented, sheet §8.6)
   and is followed by a pause of
   `command_pause_s` (Vrui's 100 ms);
7. read back ``O<n>`` and ``H<n>`` for each enabled station and ``l1`` once, and ``S`` again,
   and compare them with what was sent (units bit, ASCII, polled);
8. ``f`` if binary output was asked for, then ``C`` for continuous output (in polled mode
   `FastrakTracker.poll` sends ``P``).

With `initialise=False` nothing at all is sent (not even on reconnect): the stream is
expected to hold `items`/`binary`/`units` as configured.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from types import TracebackType
from typing import Any

import serial

from andon.client.fastrak_records import (
    FastrakCommandError,
    FastrakConfigError,
    FastrakError,
    FastrakEvent,
    FastrakFramer,
    FastrakRecord,
    FastrakReply,
    FastrakSystemStatus,
    RecordFormat,
    Units,
    check_stations,
    command_error_from_reply,
    parse_hemisphere_reply,
    parse_output_list_reply,
    parse_station_state_reply,
    parse_system_status,
)

log = logging.getLogger("andon.client.fastrak")

CTRL_Y = b"\x19"
#: pyserial read time-out of the reader loop, seconds: bounds how long stop() waits.
READ_POLL_S = 0.05


class FastrakTimeout(FastrakError):
    """No data (continuous mode) or no answer to a poll/query for `timeout_s` seconds."""

    def __init__(
        self, message: str, *, timeout_s: float, received_time: float | None = None
    ) -> None:
        self.timeout_s = timeout_s
        super().__init__(message, received_time=received_time)


class FastrakDisconnected(FastrakError):
    """The port failed (OSError/SerialException: unplugged adapter, closed pty) or could not
    be opened. `port` is the URL, `cause` the underlying exception."""

    def __init__(self, message: str, *, port: str, cause: BaseException | None = None) -> None:
        self.port = port
        self.cause = cause
        super().__init__(message, received_time=time.monotonic())


class FastrakInitError(FastrakError):
    """The initialisation sequence failed: no answer, or a readback differing from what was
    sent."""


@dataclass(frozen=True)
class FastrakConnected:
    """The port was (re-)opened and initialised. attempt : 0 for the first connection, else
    the number of open attempts this reconnection took."""

    port: str
    attempt: int
    received_time: float
    status: FastrakSystemStatus | None = None


TrackerEvent = FastrakEvent | FastrakConnected


@dataclass(frozen=True)
class FastrakConfig:
    """Settings of one FASTRAK on one port.

    port : pyserial URL or device path. baudrate : must match the unit's DIP switches
        (factory 115200; 8N1 always).
    stations : enabled stations 1–4 (a cycle holds one record per station, in order).
    units : "cm" or "in" for positions. items : output list for every station (sheet §4.3).
    binary : float32 output (``f``) instead of ASCII (``F``).
    continuous : stream (``C``) rather than answer polls (``P``).
    hemisphere : zenith of the working hemisphere in the transmitter frame (``H``; +X is the
        factory default; (0, 0, 1) = lower, for a transmitter mounted above the work area).
    initialise : False = listen only, send nothing (``andon tracker --no-init``).
    reset : send ^Y first and wait `reset_wait_s` (a FASTRAK needs about 10–15 s).
    reset_on_silence : if the first ``S`` gets no answer, ^Y and try once more.
    reset_alignment : send ``R<n>`` and ``b<n>`` so that positions are in the transmitter
        frame (what TrackerCalibration assumes).
    settle_s, command_pause_s, reply_timeout_s : init timing, seconds.
    read_timeout_s : silence longer than this while streaming (or after a poll) is reported
        once as FastrakTimeout (VRPN's watchdog uses 2 s).
    reconnect : re-open a failed port; back-off doubles from `backoff_initial_s` to
        `backoff_max_s` seconds.
    queue_size : events kept for `get`/`next_record`; the oldest are dropped when full (0 =
        no queue, callback only).
    """

    port: str
    baudrate: int = 115200
    stations: tuple[int, ...] = (1,)
    units: Units = "cm"
    items: tuple[int, ...] = (2, 4, 1)
    binary: bool = False
    continuous: bool = True
    hemisphere: tuple[float, float, float] = (1.0, 0.0, 0.0)
    initialise: bool = True
    reset: bool = False
    reset_on_silence: bool = True
    reset_alignment: bool = True
    reset_wait_s: float = 15.0
    settle_s: float = 0.2
    command_pause_s: float = 0.1
    reply_timeout_s: float = 2.0
    read_timeout_s: float = 2.0
    reconnect: bool = True
    backoff_initial_s: float = 0.1
    backoff_max_s: float = 2.0
    queue_size: int = 4096

    def __post_init__(self) -> None:
        object.__setattr__(self, "stations", check_stations(self.stations))
        object.__setattr__(self, "items", tuple(int(i) for i in self.items))
        _ = self.record_format  # validates items and units
        h = tuple(float(v) for v in self.hemisphere)
        if len(h) != 3 or not all(math.isfinite(v) for v in h):
            raise FastrakConfigError(
                f"expected 3 finite hemisphere numbers, got {list(h)}", "hemisphere"
            )
        object.__setattr__(self, "hemisphere", h)
        if self.baudrate not in (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200):
            raise FastrakConfigError(
                f"expected a FASTRAK baud rate (1200-115200), got {self.baudrate}", "baudrate"
            )

    @property
    def record_format(self) -> RecordFormat:
        """The format of the data records once initialised."""
        return RecordFormat(self.items, self.binary, self.units)


def open_port(config: FastrakConfig) -> serial.SerialBase:
    """Open `config.port` at 8N1 with no flow control (xonxoff, rtscts, dsrdtr all off)."""
    return serial.serial_for_url(
        config.port,
        baudrate=config.baudrate,
        bytesize=serial.EIGHTBITS,
        parity=serial.PARITY_NONE,
        stopbits=serial.STOPBITS_ONE,
        xonxoff=False,
        rtscts=False,
        dsrdtr=False,
        timeout=READ_POLL_S,
        write_timeout=1.0,
    )


class _Stopped(Exception):
    """The tracker is being stopped while initialising."""


def _fmt_number(v: float) -> str:
    return f"{v:g}"


def command_sequence(config: FastrakConfig) -> list[bytes]:
    """The configuration commands of step 5–6 (units, stations, alignment, hemisphere,
    output lists), in the order sent."""
    cmds = [b"u" if config.units == "cm" else b"U"]
    hx, hy, hz = (_fmt_number(v) for v in config.hemisphere)
    items = ",".join(str(i) for i in config.items)
    for n in range(1, 5):
        if n in config.stations:
            cmds.append(f"l{n},1\r".encode())
            if config.reset_alignment:
                cmds += [f"R{n}\r".encode(), f"b{n}\r".encode()]
            cmds.append(f"H{n},{hx},{hy},{hz}\r".encode())
            cmds.append(f"O{n},{items}\r".encode())
        else:
            cmds.append(f"l{n},0\r".encode())
    return cmds


class _InitSession:
    """Runs the initialisation sequence on an open port (no thread of its own)."""

    def __init__(
        self,
        port: serial.SerialBase,
        config: FastrakConfig,
        wait: Callable[[float], None],
    ) -> None:
        self.port = port
        self.config = config
        self.wait = wait
        self.framer = FastrakFramer(replace(config.record_format, binary=False), config.stations)
        self.sent: list[bytes] = []

    def send(self, cmd: bytes) -> None:
        self.port.write(cmd)
        self.port.flush()
        self.sent.append(cmd)
        if cmd.endswith(b"\r"):
            self.wait(self.config.command_pause_s)

    def await_reply(self, kind: str, station: int | None, what: str) -> FastrakReply:
        deadline = time.monotonic() + self.config.reply_timeout_s
        seen = 0
        while time.monotonic() < deadline:
            self.wait(0.0)
            data = self.port.read(self.port.in_waiting or 1)
            seen += len(data)
            for ev in self.framer.feed(data, time.monotonic()):
                if isinstance(ev, FastrakReply):
                    if ev.kind == "E":
                        raise command_error_from_reply(ev)
                    if ev.kind == kind and (station is None or ev.station == station):
                        return ev
                    log.debug("ignoring reply %r while waiting for %s", ev.raw, what)
        raise FastrakInitError(
            f"expected {what} within {self.config.reply_timeout_s:g} s, got "
            + (f"{seen} other bytes" if seen else "nothing")
        )

    def status(self) -> FastrakSystemStatus:
        self.send(b"S")
        return parse_system_status(self.await_reply("S", None, "a status record ('S')"))

    def quiet(self) -> None:
        self.send(b"c")
        self.wait(self.config.settle_s)
        self.port.reset_input_buffer()
        self.framer.flush()
        self.send(b"F")

    def run(self) -> FastrakSystemStatus:
        cfg = self.config
        if cfg.reset:
            self.send(CTRL_Y)
            self.wait(cfg.reset_wait_s)
        self.quiet()
        try:
            self.status()
        except FastrakInitError:
            if cfg.reset or not cfg.reset_on_silence:
                raise
            log.warning("no answer to 'S'; sending ^Y and waiting %.3g s", cfg.reset_wait_s)
            self.send(CTRL_Y)
            self.wait(cfg.reset_wait_s)
            self.quiet()
            self.status()
        for cmd in command_sequence(cfg):
            self.send(cmd)
        for n in cfg.stations:
            self.send(f"O{n}\r".encode())
            got = parse_output_list_reply(self.await_reply("O", n, f"the O{n} readback"))
            if got != cfg.items:
                raise FastrakInitError(
                    f"expected station {n} output list {list(cfg.items)}, got {list(got)}",
                    station=n,
                )
            self.send(f"H{n}\r".encode())
            h = parse_hemisphere_reply(self.await_reply("H", n, f"the H{n} readback"))
            if max(abs(a - b) for a, b in zip(h, cfg.hemisphere, strict=True)) > 1e-3:
                raise FastrakInitError(
                    f"expected station {n} hemisphere {list(cfg.hemisphere)}, got {list(h)}",
                    station=n,
                )
        self.send(b"l1\r")
        active = parse_station_state_reply(self.await_reply("l", None, "the l1 readback"))
        if tuple(active) != cfg.stations:
            raise FastrakInitError(
                f"expected active stations {list(cfg.stations)}, got {list(active)} (is a "
                "receiver plugged into each enabled station?)"
            )
        status = self.status()
        if status.units != cfg.units or status.binary or status.continuous:
            raise FastrakInitError(
                f"expected status {cfg.units}, ascii, polled, got {status.units}, "
                f"{'binary' if status.binary else 'ascii'}, "
                f"{'continuous' if status.continuous else 'polled'} (flags {status.flags:03X})"
            )
        if cfg.binary:
            self.send(b"f")
        if cfg.continuous:
            self.send(b"C")
        return status


@dataclass
class TrackerStats:
    """Counters of one FastrakTracker since it was opened."""

    records: int = 0
    frame_errors: int = 0
    skipped_bytes: int = 0
    replies: int = 0
    command_errors: int = 0
    timeouts: int = 0
    disconnects: int = 0
    reconnects: int = 0
    dropped_events: int = 0
    callback_errors: int = 0
    by_station: dict[int, int] = field(default_factory=dict)


class FastrakTracker:
    """A FASTRAK on one port: a context manager owning the port and its reader thread.

    on_event : called from the reader thread with every event (FastrakRecord, FastrakReply,
        FastrakFrameError, FastrakCommandError, FastrakTimeout, FastrakDisconnected,
        FastrakConnected); keep it short. Exceptions it raises are logged and counted.

    Events also go to a bounded queue read with `get` / `next_record` / `records`; the
    latest record per station is kept for `latest` and `poll`.
    """

    def __init__(
        self, config: FastrakConfig, on_event: Callable[[TrackerEvent], None] | None = None
    ) -> None:
        self.config = config
        self.on_event = on_event
        self.stats = TrackerStats()
        self.system_status: FastrakSystemStatus | None = None
        self.init_commands: list[bytes] = []
        self._queue: queue.Queue[TrackerEvent] = queue.Queue(max(config.queue_size, 1))
        self._port: serial.SerialBase | None = None
        self._port_lock = threading.Lock()
        self._cond = threading.Condition()
        self._latest: dict[int, FastrakRecord] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._framer = FastrakFramer(config.record_format, config.stations)
        self._poll_since: float | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    def __enter__(self) -> FastrakTracker:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def open(self) -> None:
        """Open and initialise the port (raising SerialException or FastrakError on
        failure), then start the reader thread."""
        if self._thread is not None:
            raise RuntimeError("FastrakTracker is already open")
        self._stop.clear()
        port, status = self._connect()
        with self._port_lock:
            self._port = port
        self._emit(FastrakConnected(self.config.port, 0, time.monotonic(), status))
        self._thread = threading.Thread(
            target=self._run, name=f"fastrak-reader {self.config.port}", daemon=False
        )
        self._thread.start()

    def close(self) -> None:
        """Stop continuous output (if this driver started it), stop and join the reader
        thread, close the port. Safe to call twice."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            with self._port_lock:
                port = self._port
                if port is not None:
                    cancel = getattr(port, "cancel_read", None)
                    if cancel is not None:
                        cancel()
            thread.join()
        with self._port_lock:
            port, self._port = self._port, None
        if port is not None:
            self._close_port(port, stop_output=True)

    def _close_port(self, port: serial.SerialBase, stop_output: bool) -> None:
        try:
            if stop_output and self.config.initialise and self.config.continuous:
                port.write(b"c")
                port.flush()
        except (serial.SerialException, OSError):
            pass
        try:
            port.close()
        except (serial.SerialException, OSError):
            pass

    def _wait(self, seconds: float) -> None:
        if self._stop.wait(seconds) if seconds > 0 else self._stop.is_set():
            raise _Stopped

    def _connect(self) -> tuple[serial.SerialBase, FastrakSystemStatus | None]:
        port = open_port(self.config)
        try:
            status = None
            if self.config.initialise:
                session = _InitSession(port, self.config, self._wait)
                try:
                    status = session.run()
                finally:
                    self.init_commands = session.sent
                self.system_status = status
            self._framer = FastrakFramer(self.config.record_format, self.config.stations)
            return port, status
        except BaseException:
            self._close_port(port, stop_output=False)
            raise

    # -- reader thread -----------------------------------------------------------------------

    def _run(self) -> None:
        cfg = self.config
        last_data = time.monotonic()
        silence_reported = False
        backoff = cfg.backoff_initial_s
        attempts = 0
        try:
            while not self._stop.is_set():
                port = self._port
                if port is None:
                    if not cfg.reconnect or self._stop.wait(backoff):
                        break
                    attempts += 1
                    try:
                        new_port, status = self._connect()
                    except _Stopped:
                        break
                    except (serial.SerialException, OSError, FastrakError) as exc:
                        log.debug("reconnect attempt %d to %s failed: %s", attempts, cfg.port, exc)
                        backoff = min(backoff * 2.0, cfg.backoff_max_s)
                        continue
                    with self._port_lock:
                        self._port = new_port
                    self.stats.reconnects += 1
                    self._emit(FastrakConnected(cfg.port, attempts, time.monotonic(), status))
                    backoff, attempts = cfg.backoff_initial_s, 0
                    last_data, silence_reported = time.monotonic(), False
                    continue
                try:
                    data = port.read(port.in_waiting or 1)
                except (serial.SerialException, OSError) as exc:
                    if self._stop.is_set():
                        break
                    self._lost(port, exc)
                    continue
                now = time.monotonic()
                if data:
                    last_data, silence_reported = now, False
                    for ev in self._framer.feed(data, now):
                        self._emit(ev)
                    continue
                watching = cfg.continuous or not cfg.initialise or self._poll_since is not None
                since = last_data if self._poll_since is None else max(last_data, self._poll_since)
                if watching and not silence_reported and now - since > cfg.read_timeout_s:
                    silence_reported = True
                    for ev in self._framer.flush():
                        self._emit(ev)
                    self._emit(
                        FastrakTimeout(
                            f"expected data from {cfg.port} within {cfg.read_timeout_s:g} s, "
                            f"got none for {now - since:.2f} s",
                            timeout_s=cfg.read_timeout_s,
                            received_time=now,
                        )
                    )
        finally:
            with self._port_lock:
                port, self._port = self._port, None
            if port is not None:
                self._close_port(port, stop_output=True)

    def _lost(self, port: serial.SerialBase, exc: BaseException) -> None:
        with self._port_lock:
            self._port = None
        self._close_port(port, stop_output=False)
        for ev in self._framer.flush():
            self._emit(ev)
        self._emit(
            FastrakDisconnected(
                f"expected the port {self.config.port} to stay open, got {exc}",
                port=self.config.port,
                cause=exc,
            )
        )

    def _emit(self, event: TrackerEvent) -> None:
        st = self.stats
        if isinstance(event, FastrakRecord):
            st.records += 1
            st.by_station[event.station] = st.by_station.get(event.station, 0) + 1
            self._deliver(event)  # queued before poll() is woken, so it finds it there
            with self._cond:
                self._latest[event.station] = event
                self._cond.notify_all()
            return
        if isinstance(event, FastrakReply):
            st.replies += 1
            if event.kind == "E":
                event_err = command_error_from_reply(event)
                st.command_errors += 1
                self._deliver(event_err)
                return
        elif isinstance(event, FastrakTimeout):
            st.timeouts += 1
        elif isinstance(event, FastrakDisconnected):
            st.disconnects += 1
        elif isinstance(event, FastrakError):
            st.frame_errors += 1
            st.skipped_bytes += len(event.raw)
        if isinstance(event, FastrakError):
            log.warning("%s", event.message)
        self._deliver(event)

    def _deliver(self, event: TrackerEvent) -> None:
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:
                self.stats.callback_errors += 1
                log.exception("FastrakTracker callback failed on %r", event)
        if self.config.queue_size <= 0:
            return
        while True:
            try:
                self._queue.put_nowait(event)
                return
            except queue.Full:
                try:
                    self._queue.get_nowait()
                    self.stats.dropped_events += 1
                except queue.Empty:
                    pass

    # -- consumers ---------------------------------------------------------------------------

    def get(self, timeout: float | None = None) -> TrackerEvent | None:
        """The next event from the queue, or None after `timeout` seconds."""
        try:
            return self._queue.get(timeout=timeout)
        except queue.Empty:
            return None

    def next_record(self, timeout: float = 1.0) -> FastrakRecord:
        """The next record from the queue (other events are skipped: they were already
        counted, logged and given to the callback). Raises FastrakTimeout."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            ev = self.get(timeout=max(left, 0.0)) if left > 0 else None
            if ev is None:
                raise FastrakTimeout(
                    f"expected a record within {timeout:g} s, got none", timeout_s=timeout
                )
            if isinstance(ev, FastrakRecord):
                return ev

    def events(self, timeout: float = 1.0) -> Iterator[TrackerEvent]:
        """Iterate over events until none arrives for `timeout` seconds."""
        while (ev := self.get(timeout)) is not None:
            yield ev

    def latest(self, station: int) -> FastrakRecord | None:
        """The most recent record of `station`, if any."""
        with self._cond:
            return self._latest.get(station)

    def write(self, data: bytes) -> None:
        """Write raw bytes to the unit (locked; raises FastrakDisconnected without a port)."""
        with self._port_lock:
            port = self._port
            if port is None:
                raise FastrakDisconnected(
                    f"expected an open port {self.config.port}, got none (reconnecting)",
                    port=self.config.port,
                )
            try:
                port.write(data)
                port.flush()
            except (serial.SerialException, OSError) as exc:
                raise FastrakDisconnected(
                    f"expected to write to {self.config.port}, got {exc}",
                    port=self.config.port,
                    cause=exc,
                ) from exc

    def poll(self, timeout: float = 1.0) -> dict[int, FastrakRecord]:
        """Send ``P`` and wait for one new record from every enabled station (polled mode).

        Returns {station: record}. Raises FastrakTimeout naming the stations missing."""
        t0 = time.monotonic()
        self._poll_since = t0
        try:
            self.write(b"P")
            want = self.config.stations

            def fresh() -> list[int]:
                return [s for s in want if (r := self._latest.get(s)) and r.received_time >= t0]

            with self._cond:
                ok = self._cond.wait_for(lambda: len(fresh()) == len(want), timeout)
                got = fresh()
                if not ok:
                    raise FastrakTimeout(
                        f"expected records from stations {list(want)} within {timeout:g} s of "
                        f"'P', got {got or 'none'}",
                        timeout_s=timeout,
                    )
                return {s: self._latest[s] for s in want}
        finally:
            self._poll_since = None


def describe_event(event: TrackerEvent) -> dict[str, Any]:
    """A JSON-ready description of a non-record event (for logs and `andon tracker`)."""
    if isinstance(event, FastrakConnected):
        return {"event": "connected", "port": event.port, "attempt": event.attempt}
    if isinstance(event, FastrakReply):
        return {"event": "reply", "kind": event.kind, "raw": event.raw.decode("latin-1")}
    if isinstance(event, FastrakError):
        kind = {
            FastrakTimeout: "timeout",
            FastrakDisconnected: "disconnected",
            FastrakCommandError: "command_error",
        }.get(type(event), "frame_error")
        return {
            "event": kind,
            "message": event.message,
            "station": event.station,
            "bytes": len(event.raw),
        }
    return {"event": "record", **event.to_json()}
