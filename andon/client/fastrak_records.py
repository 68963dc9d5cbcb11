"""Polhemus FASTRAK records: output lists, record parsing and stream framing. No I/O.

Everything here follows the protocol fact sheet (`shared/data/fastrak/PROTOCOL.md`, cited
as "sheet §N"); the I/O side (port, init sequence, reader thread) is `andon.client.fastrak`.

Record layout (sheet §4.2–§4.6). A data record is a 3-byte ASCII header ``'0'``, station
``'1'..'4'``, status character (space = no error, otherwise a BIT letter, §4.8), followed by
the items of the station's output list (``O<n>,items``):

========  ===========================  ======================  ==========================
item      content                      ASCII                   binary (``f``)
========  ===========================  ======================  ==========================
0         space                        1 byte                  1 byte 0x20
1         CR LF                        2 bytes                 2 bytes 0x0D 0x0A
2         x, y, z position             3 × ``Sxxx.xx`` = 21    3 × float32 LE = 12
4         azimuth, elevation, roll     3 × ``Sxxx.xx`` = 21    3 × float32 LE = 12
11        quaternion q0 (w), q1..q3    4 × ``Sx.xxxx`` = 28    4 × float32 LE = 16
========  ===========================  ======================  ==========================

Only these items are supported. Item 11's binary width is missing from the manual's binary
table; 16 bytes is what VRPN and VESS use (sheet §4.3, unconfirmed on hardware). The stylus
item 16 is not supported because its width is undocumented (sheet §8.1).

ASCII numbers are fixed 7-character fields with no separator, so adjacent fields can touch
(``-0.7601-0.2656``); they are parsed by column, never by whitespace (sheet §4.4). Binary
numbers are IEEE-754 float32, little-endian; the header and items 0 and 1 stay ASCII in
binary mode (sheet §4.5). There is no high-bit sync flag on FASTRAK binary records (that was
the older 3SPACE tracker, sheet §6), so framing relies on header, trailer and value checks.

Frames: positions are in the transmitter (reference) frame, +X forward, +Y right, +Z down,
in the units set with ``U`` (inches) / ``u`` (centimetres). Orientation rotates receiver
(sensor) vectors into the transmitter frame: R = Rz(az)·Ry(el)·Rx(roll) (sheet §5.2) and
item 11 is the Hamilton quaternion of the same R (sheet §5.3, decoded from a garbled
equation: unconfirmed on hardware).
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

from andon.engine.errors import InputError
from andon.engine.geometry import (
    QUATERNION_NORM_TOLERANCE,
    Pose,
    normalize_quaternion,
    quaternion_from_euler_zyx,
)

Units = Literal["in", "cm"]

ITEM_SPACE = 0
ITEM_CRLF = 1
ITEM_POSITION = 2
ITEM_EULER = 4
ITEM_QUATERNION = 11

#: bytes per item in ASCII (``F``) and binary (``f``) output (sheet §4.3).
ASCII_ITEM_SIZE: dict[int, int] = {0: 1, 1: 2, 2: 21, 4: 21, 11: 28}
BINARY_ITEM_SIZE: dict[int, int] = {0: 1, 1: 2, 2: 12, 4: 12, 11: 16}
#: numbers per value item.
ITEM_NUMBERS: dict[int, int] = {2: 3, 4: 3, 11: 4}
HEADER_SIZE = 3
ASCII_FIELD = 7

#: metres per tracker unit.
METRES_PER_UNIT: dict[str, float] = {"in": 0.0254, "cm": 0.01}
#: largest accepted |coordinate| in tracker units: the capacity of an ``Sxxx.xx`` field. The
#: working range is 30 in (76 cm), 120 in at reduced accuracy (sheet §4.4).
MAX_POSITION = 1000.0
#: slack on the angle ranges az, roll ∈ [−180, 180], el ∈ [−90, 90] (sheet §5.2), degrees.
ANGLE_TOLERANCE_DEG = 0.01
#: largest reply ('2' record) accepted while framing; the status record is 55 bytes.
MAX_REPLY_SIZE = 128
#: skipped bytes reported in one FastrakFrameError at most (longer runs are split).
MAX_GARBAGE_REPORT = 4096

# BIT error characters (sheet §4.8): the character's ASCII code is the BIT number.
_STATUS_RANGES: list[tuple[str, str, str]] = [
    ("A", "L", "transmitter/receiver linearity error"),
    ("T", "W", "receiver/transmitter PROM error"),
    ("X", "Z", "characterization/coil validity error"),
    ("a", "g", "self-calibration limit error"),
    ("t", "u", "compensation error"),
]
_STATUS_SINGLE: dict[str, str] = {
    "j": "signal saturation",
    "k": "low signal",
    "l": "maximum signal element zero",
    "m": "EEPROM checksum error",
    "s": "normal position vector reset",
    "v": "no CRT sync",
    "w": "EEPROM write error",
    "x": "receiver out of motion box",
    "y": "Euler angles outside the angular envelope",
    "z": "reserved",
}
#: status characters that make a record suspect (sheet §4.8: "flag x, y, j, k"); the manual
#: tells applications that depend on the envelope to ignore records carrying 'y'.
FLAGGED_STATUS = frozenset("xyjk")


def status_message(status: str) -> str | None:
    """Meaning of a record's status character; None for a space (no error).

    Per the manual, a letter is the last BIT error found; VRPN's authors call 'A'–'F' weak
    signals seen in normal operation (sheet §4.8, §8.12): treat letters as warnings.
    """
    if status == " ":
        return None
    if status in _STATUS_SINGLE:
        return f"BIT {ord(status)} '{status}': {_STATUS_SINGLE[status]}"
    for lo, hi, text in _STATUS_RANGES:
        if lo <= status <= hi:
            return f"BIT {ord(status)} '{status}': {text}"
    return f"BIT {ord(status)} '{status}': undocumented BIT code"


class FastrakError(Exception):
    """A FASTRAK protocol or link failure.

    message : what was expected and what came.
    raw : the bytes concerned (a broken record, skipped garbage, a reply), possibly empty.
    station : the station concerned (1–4) when known.
    received_time : monotonic seconds when the bytes arrived (or the failure was seen).
    """

    def __init__(
        self,
        message: str,
        *,
        raw: bytes = b"",
        station: int | None = None,
        received_time: float | None = None,
    ) -> None:
        self.message = message
        self.raw = bytes(raw)
        self.station = station
        self.received_time = received_time
        super().__init__(message)


class FastrakRecordError(FastrakError):
    """A data record whose bytes or values are invalid (never turned into a pose)."""


class FastrakFrameError(FastrakError):
    """Bytes skipped while resynchronising: garbage between records or a broken record.

    `raw` holds exactly the skipped bytes; `message` the first reason a candidate record
    there was rejected.
    """


class FastrakCommandError(FastrakError):
    """The unit's command error record (``'2', ' ', 'E'``, sheet §4.7).

    code : the ``EC`` error code (−1 missing field, −2 non-numeric, −3 out of range,
        −4 frequency not configured, −5 buffer limits, −99 undefined command), or None.
    command : the offending command as echoed by the unit.
    """

    def __init__(self, message: str, *, code: int | None, command: str, raw: bytes = b"") -> None:
        self.code = code
        self.command = command
        super().__init__(message, raw=raw)


class FastrakConfigError(InputError):
    """A FASTRAK setting the user can fix (output list, units, stations)."""


@dataclass(frozen=True)
class RecordFormat:
    """What each data record holds: the output list, ASCII or binary, and the units.

    items : output-list item codes (sheet §4.3); supported 0, 1, 2, 4, 11. The list must end
        with item 0 (space) or 1 (CR LF): the trailer is what makes resynchronisation safe
        in binary streams (sheet §4.9).
    binary : True for ``f`` (float32 little-endian), False for ``F`` (ASCII).
    units : "in" (``U``) or "cm" (``u``), the unit of positions.
    """

    items: tuple[int, ...] = (2, 4, 1)
    binary: bool = False
    units: Units = "in"

    def __post_init__(self) -> None:
        items = tuple(int(i) for i in self.items)
        object.__setattr__(self, "items", items)
        if not items:
            raise FastrakConfigError("expected a non-empty output list, got []", "items")
        for i in items:
            if i not in ASCII_ITEM_SIZE:
                raise FastrakConfigError(
                    f"expected output items from {sorted(ASCII_ITEM_SIZE)}, got {i}", "items"
                )
        for i in ITEM_NUMBERS:
            if items.count(i) > 1:
                raise FastrakConfigError(
                    f"expected item {i} at most once, got {items.count(i)} times", "items"
                )
        if items[-1] not in (ITEM_SPACE, ITEM_CRLF):
            raise FastrakConfigError(
                "expected the output list to end with item 0 (space) or 1 (CR LF) so that "
                f"records can be delimited, got {list(items)}",
                "items",
            )
        if self.units not in METRES_PER_UNIT:
            raise FastrakConfigError(f"expected units 'in' or 'cm', got {self.units!r}", "units")
        if HEADER_SIZE + sum(ASCII_ITEM_SIZE[i] for i in items) > 254:
            raise FastrakConfigError("expected a record of at most 254 bytes", "items")

    @property
    def sizes(self) -> dict[int, int]:
        """Bytes per item in this format."""
        return BINARY_ITEM_SIZE if self.binary else ASCII_ITEM_SIZE

    @property
    def length(self) -> int:
        """Bytes per data record, header included (e.g. 47 for ASCII 2,4,1; 29 binary)."""
        return HEADER_SIZE + sum(self.sizes[i] for i in self.items)

    def offsets(self) -> list[tuple[int, int]]:
        """(item, byte offset in the record) for each item of the list."""
        out, pos = [], HEADER_SIZE
        for i in self.items:
            out.append((i, pos))
            pos += self.sizes[i]
        return out

    def line_end_offsets(self) -> frozenset[int]:
        """Offsets of the LF bytes of the CR LF items (where a LF may appear in ASCII)."""
        return frozenset(pos + 1 for i, pos in self.offsets() if i == ITEM_CRLF)

    @property
    def has_position(self) -> bool:
        return ITEM_POSITION in self.items

    @property
    def has_euler(self) -> bool:
        return ITEM_EULER in self.items

    @property
    def has_quaternion(self) -> bool:
        return ITEM_QUATERNION in self.items

    @property
    def name(self) -> str:
        return "binary" if self.binary else "ascii"


def parse_items(text: str) -> tuple[int, ...]:
    """An output list written as ``"2,4,1"`` → (2, 4, 1) (checked by RecordFormat)."""
    parts = [p.strip() for p in text.split(",")]
    try:
        items = tuple(int(p) for p in parts)
    except ValueError:
        raise FastrakConfigError(
            f"expected comma-separated item numbers such as 2,4,1, got {text!r}", "items"
        ) from None
    RecordFormat(items)
    return items


def parse_stations(text: str) -> tuple[int, ...]:
    """A station list written as ``"1,2"`` → (1, 2): distinct stations 1–4, sorted."""
    try:
        stations = sorted({int(p) for p in text.split(",")})
    except ValueError:
        raise FastrakConfigError(
            f"expected comma-separated stations 1-4 such as 1,2, got {text!r}", "stations"
        ) from None
    return check_stations(stations)


def check_stations(stations: Iterable[int]) -> tuple[int, ...]:
    """Validate stations (1–4, at least one) and return them sorted and distinct."""
    out = tuple(sorted({int(s) for s in stations}))
    if not out or any(s < 1 or s > 4 for s in out):
        raise FastrakConfigError(f"expected stations between 1 and 4, got {list(out)}", "stations")
    return out


Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class FastrakRecord:
    """One data record of one station, validated.

    station : 1–4.
    status : the status/BIT character, " " for no error (sheet §4.8).
    position : (x, y, z) of the receiver in the transmitter frame (+X forward, +Y right,
        +Z down), in `units`; None if the output list has no item 2.
    euler : (azimuth, elevation, roll) in degrees, R = Rz(az)·Ry(el)·Rx(roll); None without
        item 4.
    quaternion : (w, x, y, z) as sent (not renormalised; ASCII has 4 decimals), rotating
        receiver vectors into the transmitter frame; None without item 11.
    received_time : time.monotonic() seconds when the record's first byte was read.
    units : "in" or "cm".
    raw : the record's bytes.

    Raises FastrakRecordError for non-finite or out-of-range values (|coordinate| >
    MAX_POSITION, angles outside az/roll ±180°, el ±90°, |q| off 1 by more than 1e-3).
    """

    station: int
    status: str
    position: Vec3 | None
    euler: Vec3 | None
    quaternion: Quat | None
    received_time: float
    units: Units = "in"
    raw: bytes = field(default=b"", repr=False)

    def __post_init__(self) -> None:
        where: dict[str, Any] = dict(
            raw=self.raw, station=self.station, received_time=self.received_time
        )
        if self.station not in (1, 2, 3, 4):
            raise FastrakRecordError(f"expected station 1-4, got {self.station}", **where)
        s = self.status
        if len(s) != 1 or not (s == " " or (s.isascii() and s.isalpha())):
            raise FastrakRecordError(
                f"expected a status of a space or a letter, got {self.status!r}", **where
            )
        if self.units not in METRES_PER_UNIT:
            raise FastrakRecordError(f"expected units 'in' or 'cm', got {self.units!r}", **where)
        for name, value, n in (
            ("position", self.position, 3),
            ("euler", self.euler, 3),
            ("quaternion", self.quaternion, 4),
        ):
            if value is None:
                continue
            vals = tuple(float(v) for v in value)
            if len(vals) != n:
                raise FastrakRecordError(f"expected {n} {name} values, got {len(vals)}", **where)
            if not all(math.isfinite(v) for v in vals):
                raise FastrakRecordError(
                    f"expected finite {name} values, got {list(vals)}", **where
                )
            object.__setattr__(self, name, vals)
        if self.position is not None and max(abs(v) for v in self.position) > MAX_POSITION:
            raise FastrakRecordError(
                f"expected |position| <= {MAX_POSITION:g} {self.units}, got {list(self.position)}",
                **where,
            )
        if self.euler is not None:
            az, el, roll = self.euler
            tol = ANGLE_TOLERANCE_DEG
            if abs(az) > 180 + tol or abs(el) > 90 + tol or abs(roll) > 180 + tol:
                raise FastrakRecordError(
                    "expected azimuth and roll in [-180, 180] and elevation in [-90, 90] "
                    f"degrees, got {list(self.euler)}",
                    **where,
                )
        if self.quaternion is not None:
            norm = math.sqrt(sum(v * v for v in self.quaternion))
            if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
                raise FastrakRecordError(
                    f"expected a unit quaternion (|q| within {QUATERNION_NORM_TOLERANCE} of 1), "
                    f"got |q| = {norm:.6g}",
                    **where,
                )

    @property
    def status_ok(self) -> bool:
        """True when the status character is a space (no BIT error)."""
        return self.status == " "

    @property
    def flagged(self) -> bool:
        """True for the status letters that make the pose suspect: x, y, j, k."""
        return self.status in FLAGGED_STATUS

    @property
    def status_message(self) -> str | None:
        """Meaning of the status character (None when OK)."""
        return status_message(self.status)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict: station, status, position/euler/quaternion (those present),
        units, time (the monotonic received time, seconds)."""
        out: dict[str, Any] = {"station": self.station, "status": self.status}
        if self.position is not None:
            out["position"] = list(self.position)
        if self.euler is not None:
            out["euler"] = list(self.euler)
        if self.quaternion is not None:
            out["quaternion"] = list(self.quaternion)
        out["units"] = self.units
        out["time"] = self.received_time
        if not self.status_ok:
            out["status_message"] = self.status_message
        return out


@dataclass(frozen=True)
class FastrakReply:
    """A ``'2'`` record: a status, readback or error record (sheet §4.7), terminated by
    CR LF.

    station : the station digit (1–4), or None for a blank (error and ``T`` records).
    kind : the third byte: 'S' status, 'O' output list, 'l' station state, 'H' hemisphere,
        'E' command error, ...
    payload : bytes between the 3-byte header and the CR LF.
    raw : the whole record.
    """

    station: int | None
    kind: str
    payload: bytes
    raw: bytes
    received_time: float


FastrakEvent = FastrakRecord | FastrakReply | FastrakError


_NUMBER = re.compile(rb" *([+-]?) *(\d+(?:\.\d*)?|\.\d+) *")


def parse_ascii_number(field_bytes: bytes) -> float:
    """One fixed-width ASCII number (``Sxxx.xx`` or ``Sx.xxxx``): blanks, an optional sign
    (possibly separated from its digits by blanks), digits. Raises ValueError.

    Unconfirmed (sheet §4.4, §8.3): the right-justified printf layout was seen in one real
    log only; whether the unit prints ``-0.00`` and what it prints for |value| ≥ 1000 are
    unknown. Both ``-0.00`` and a lone ``+`` sign are accepted."""
    m = _NUMBER.fullmatch(field_bytes)
    if m is None:
        raise ValueError(f"expected a number, got {field_bytes!r}")
    value = float(m.group(2))
    return -value if m.group(1) == b"-" else value


def _describe(data: bytes | bytearray) -> str:
    return repr(bytes(data))


def parse_record(
    data: bytes,
    fmt: RecordFormat,
    received_time: float = 0.0,
    stations: Iterable[int] = (1, 2, 3, 4),
) -> FastrakRecord:
    """Parse one complete data record of `fmt`. Raises FastrakRecordError naming the byte."""
    raw = bytes(data)
    station_set = set(stations)
    station = raw[1] - 0x30 if len(raw) > 1 else None
    where: dict[str, Any] = dict(raw=raw, received_time=received_time)
    if len(raw) != fmt.length:
        raise FastrakRecordError(
            f"expected a {fmt.length}-byte {fmt.name} record, got {len(raw)} bytes",
            station=station,
            **where,
        )
    if raw[0] != 0x30:
        raise FastrakRecordError(
            f"expected record type '0' at byte 0, got {_describe(raw[:1])}", **where
        )
    if station not in station_set:
        raise FastrakRecordError(
            f"expected a station in {sorted(station_set)} at byte 1, got {_describe(raw[1:2])}",
            **where,
        )
    status = chr(raw[2])
    if not (status == " " or (status.isascii() and status.isalpha())):
        raise FastrakRecordError(
            f"expected a status of a space or a letter at byte 2, got {_describe(raw[2:3])}",
            station=station,
            **where,
        )
    values: dict[int, tuple[float, ...]] = {}
    for item, pos in fmt.offsets():
        size = fmt.sizes[item]
        chunk = raw[pos : pos + size]
        if item == ITEM_SPACE:
            if chunk != b" ":
                raise FastrakRecordError(
                    f"expected a space (item 0) at byte {pos}, got {_describe(chunk)}",
                    station=station,
                    **where,
                )
        elif item == ITEM_CRLF:
            if chunk != b"\r\n":
                raise FastrakRecordError(
                    f"expected CR LF (item 1) at bytes {pos}-{pos + 1}, got {_describe(chunk)}",
                    station=station,
                    **where,
                )
        elif fmt.binary:
            values[item] = struct.unpack(f"<{ITEM_NUMBERS[item]}f", chunk)
        else:
            nums = []
            for k in range(ITEM_NUMBERS[item]):
                f = chunk[k * ASCII_FIELD : (k + 1) * ASCII_FIELD]
                try:
                    nums.append(parse_ascii_number(f))
                except ValueError:
                    at = pos + k * ASCII_FIELD
                    raise FastrakRecordError(
                        f"expected a number in item {item} at bytes {at}-{at + 6}, got "
                        f"{_describe(f)}",
                        station=station,
                        **where,
                    ) from None
            values[item] = tuple(nums)
    pos3 = values.get(ITEM_POSITION)
    eul = values.get(ITEM_EULER)
    quat = values.get(ITEM_QUATERNION)
    assert station is not None
    return FastrakRecord(
        station=station,
        status=status,
        position=None if pos3 is None else (pos3[0], pos3[1], pos3[2]),
        euler=None if eul is None else (eul[0], eul[1], eul[2]),
        quaternion=None if quat is None else (quat[0], quat[1], quat[2], quat[3]),
        received_time=received_time,
        units=fmt.units,
        raw=raw,
    )


class FastrakFramer:
    """Split a byte stream into data records, replies and reports of skipped bytes.

    Feed it whatever the port returned with the time it was read; it returns the events
    completed so far, in stream order. Resynchronisation (sheet §4.9): a candidate starts at
    ``'0'`` + an expected station + a space or letter (data) or ``'2'`` + a station or blank
    + a letter (reply). A data candidate is accepted only when the whole record validates:
    length, every space and CR LF item in place, each number well formed and in range
    (see FastrakRecord). A reply must be printable ASCII up to a CR LF within
    MAX_REPLY_SIZE bytes. A rejected candidate advances the stream by one byte only, so a
    record starting inside a broken one is still found. Skipped bytes are reported as one
    FastrakFrameError per run, emitted just before the next good record or reply (or by
    flush()), so a garbage burst or a record with a dropped byte gives exactly one error and
    never a bogus pose. In ASCII mode a line end where the record has none rejects the
    candidate at once instead of waiting for its full length.

    Records of stations not in `stations` are treated as garbage. `fmt` may be replaced
    between feeds (the driver switches to binary after configuring in ASCII).
    """

    def __init__(self, fmt: RecordFormat, stations: Iterable[int] = (1,)) -> None:
        self.fmt = fmt
        self.stations = check_stations(stations)
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._chunks: list[tuple[int, float]] = []  # (stream offset of a chunk start, time)
        self._garbage = bytearray()
        self._garbage_reason: str | None = None
        self._garbage_station: int | None = None
        self._garbage_time: float | None = None

    @property
    def pending(self) -> int:
        """Bytes held: an incomplete record plus unreported skipped bytes."""
        return len(self._buf) + len(self._garbage)

    def feed(self, data: bytes, received_time: float) -> list[FastrakEvent]:
        """Add bytes read at `received_time` (monotonic s); return the completed events."""
        if data:
            self._chunks.append((self._base + len(self._buf), received_time))
            self._buf += data
        events: list[FastrakEvent] = []
        while self._buf:
            verdict = self._examine()
            if verdict is None:
                break
            if isinstance(verdict, str):
                self._skip(verdict, events)
                continue
            self._report_garbage(events)
            events.append(verdict)
            self._consume(len(verdict.raw))
        self._prune_chunks()
        return events

    def flush(self) -> list[FastrakEvent]:
        """Report everything held (an incomplete record counts as skipped) and clear."""
        events: list[FastrakEvent] = []
        if self._buf:
            if self._garbage_reason is None:
                self._garbage_reason = (
                    f"expected a complete record, got {len(self._buf)} bytes before the stream "
                    "stopped"
                )
                self._garbage_time = self._time_at(self._base)
            self._garbage += self._buf
            self._consume(len(self._buf))
        self._report_garbage(events)
        self._chunks.clear()
        return events

    # -- internals -------------------------------------------------------------------------

    def _time_at(self, offset: int) -> float:
        t = self._chunks[0][1] if self._chunks else 0.0
        for start, when in self._chunks:
            if start > offset:
                break
            t = when
        return t

    def _prune_chunks(self) -> None:
        # keep the last chunk starting at or before _base, and all after it
        while len(self._chunks) > 1 and self._chunks[1][0] <= self._base:
            self._chunks.pop(0)

    def _consume(self, n: int) -> None:
        del self._buf[:n]
        self._base += n

    def _skip(self, reason: str, events: list[FastrakEvent]) -> None:
        if self._garbage_reason is None:
            self._garbage_reason = reason
            self._garbage_time = self._time_at(self._base)
            st = self._buf[1] - 0x30 if len(self._buf) > 1 and self._buf[0] == 0x30 else None
            self._garbage_station = st if st in self.stations else None
        # skip to the next possible header byte in one go
        nxt = len(self._buf)
        for marker in (0x30, 0x32):
            i = self._buf.find(marker, 1)
            if i != -1:
                nxt = min(nxt, i)
        self._garbage += self._buf[:nxt]
        self._consume(nxt)
        if len(self._garbage) >= MAX_GARBAGE_REPORT:
            self._report_garbage(events)

    def _report_garbage(self, events: list[FastrakEvent]) -> None:
        if not self._garbage:
            return
        n = len(self._garbage)
        events.append(
            FastrakFrameError(
                f"skipped {n} byte{'s' if n != 1 else ''}: {self._garbage_reason}",
                raw=bytes(self._garbage),
                station=self._garbage_station,
                received_time=self._garbage_time,
            )
        )
        self._garbage.clear()
        self._garbage_reason = None
        self._garbage_station = None
        self._garbage_time = None

    def _examine(self) -> FastrakRecord | FastrakReply | str | None:
        """The event at the buffer's start, a rejection reason, or None (need more bytes)."""
        buf = self._buf
        b0 = buf[0]
        if b0 == 0x30:
            return self._examine_record()
        if b0 == 0x32:
            return self._examine_reply()
        return f"expected a record header ('0' or '2'), got {_describe(buf[:1])}"

    def _examine_record(self) -> FastrakRecord | str | None:
        buf, fmt = self._buf, self.fmt
        n = len(buf)
        if n >= 2 and buf[1] - 0x30 not in self.stations:
            return (
                f"expected a station in {list(self.stations)} after '0', got {_describe(buf[1:2])}"
            )
        if n >= 3:
            s = chr(buf[2])
            if not (s == " " or (s.isascii() and s.isalpha())):
                return f"expected a status (space or letter) at byte 2, got {_describe(buf[2:3])}"
        if n < 3:
            return None
        length = fmt.length
        if not fmt.binary:
            allowed = fmt.line_end_offsets()
            end = min(n, length)
            i = buf.find(b"\n", HEADER_SIZE, end)
            while i != -1:
                if i not in allowed:
                    return (
                        f"station {buf[1] - 0x30} record: expected a {length}-byte ascii record, "
                        f"got a line end at byte {i}"
                    )
                i = buf.find(b"\n", i + 1, end)
        if n < length:
            return None
        t = self._time_at(self._base)
        try:
            return parse_record(bytes(buf[:length]), fmt, t, self.stations)
        except FastrakRecordError as exc:
            return f"station {buf[1] - 0x30} record: {exc.message}"

    def _examine_reply(self) -> FastrakReply | str | None:
        buf = self._buf
        n = len(buf)
        if n >= 2 and buf[1] not in b"1234 ":
            return f"expected a station or blank after '2', got {_describe(buf[1:2])}"
        if n >= 3 and not (0x41 <= buf[2] <= 0x5A or 0x61 <= buf[2] <= 0x7A):
            return f"expected a reply letter at byte 2, got {_describe(buf[2:3])}"
        if n < 3:
            return None
        end = buf.find(b"\r\n", HEADER_SIZE, MAX_REPLY_SIZE)
        body = buf[HEADER_SIZE : end if end != -1 else min(n, MAX_REPLY_SIZE)]
        for k, c in enumerate(body):
            if not 0x20 <= c <= 0x7E and not (c == 0x0D and k == len(body) - 1 and end == -1):
                return f"expected printable ASCII in a reply, got {_describe(bytes([c]))}"
        if end == -1:
            if n >= MAX_REPLY_SIZE:
                return f"expected CR LF within {MAX_REPLY_SIZE} bytes of a reply header"
            return None
        raw = bytes(buf[: end + 2])
        station = None if raw[1] == 0x20 else raw[1] - 0x30
        return FastrakReply(
            station=station,
            kind=chr(raw[2]),
            payload=raw[HEADER_SIZE:end],
            raw=raw,
            received_time=self._time_at(self._base),
        )


# -- replies -------------------------------------------------------------------------------


@dataclass(frozen=True)
class FastrakSystemStatus:
    """The ``S`` system status record (55 bytes, sheet §4.7).

    flags : the 3-hex-digit system flags (0x3F0 = polled, no compensation, inches, ASCII).
    binary, centimetres, compensation, continuous, tracker : flag bits 0–4.
    bit_error : the BIT error number, None when blank (no error).
    sensor_map : byte 13, presumably a hex map of the present receivers (unconfirmed).
    version : software version (bytes 16–21), system_id : 32-character ID (bytes 22–53).
    """

    flags: int
    binary: bool
    centimetres: bool
    compensation: bool
    continuous: bool
    tracker: bool
    bit_error: int | None
    sensor_map: str
    version: str
    system_id: str
    station: int | None

    @property
    def units(self) -> Units:
        return "cm" if self.centimetres else "in"


def _expect_reply(reply: FastrakReply, kind: str) -> None:
    if reply.kind != kind:
        raise FastrakError(
            f"expected a '{kind}' reply, got '{reply.kind}': {_describe(reply.raw)}",
            raw=reply.raw,
            station=reply.station,
        )


def parse_system_status(reply: FastrakReply) -> FastrakSystemStatus:
    """Decode an ``S`` reply. The flags are decoded as a hex number, not per character
    (sheet §4.7). Requires at least the flags and BIT fields; the rest is best effort."""
    _expect_reply(reply, "S")
    raw = reply.raw
    text = raw.decode("ascii", errors="replace")
    if len(raw) < 11:
        raise FastrakError(
            f"expected a 55-byte status record, got {len(raw)} bytes: {_describe(raw)}", raw=raw
        )
    try:
        flags = int(text[3:6], 16)
    except ValueError:
        raise FastrakError(
            f"expected 3 hex digits of system flags at bytes 3-5, got {text[3:6]!r}", raw=raw
        ) from None
    bit_text = text[6:9].strip()
    try:
        bit_error = int(bit_text) if bit_text else None
    except ValueError:
        raise FastrakError(
            f"expected a BIT error number at bytes 6-8, got {text[6:9]!r}", raw=raw
        ) from None
    if bit_error == 0:
        bit_error = None
    return FastrakSystemStatus(
        flags=flags,
        binary=bool(flags & 1),
        centimetres=bool(flags & 2),
        compensation=bool(flags & 4),
        continuous=bool(flags & 8),
        tracker=bool(flags & 16),
        bit_error=bit_error,
        sensor_map=text[12:13],
        version=text[15:21].strip(),
        system_id=text[21:53].strip(),
        station=reply.station,
    )


def parse_output_list_reply(reply: FastrakReply) -> tuple[int, ...]:
    """Items of an ``O<n>`` readback: one right-justified 2-character field per item
    (``21O 2 4 1`` → (2, 4, 1); ``21O 21116 0`` → (2, 11, 16, 0)), sheet §4.7."""
    _expect_reply(reply, "O")
    body = reply.payload.decode("ascii")
    if len(body) % 2:
        raise FastrakError(
            f"expected 2-character item fields in an O readback, got {body!r}", raw=reply.raw
        )
    try:
        return tuple(int(body[k : k + 2]) for k in range(0, len(body), 2))
    except ValueError:
        raise FastrakError(
            f"expected item numbers in an O readback, got {body!r}", raw=reply.raw
        ) from None


def parse_station_state_reply(reply: FastrakReply) -> tuple[int, ...]:
    """Active stations of an ``l<n>`` readback (``21l1100`` → (1, 2)), sheet §4.7."""
    _expect_reply(reply, "l")
    body = reply.payload.decode("ascii")
    if len(body) != 4 or set(body) - {"0", "1"}:
        raise FastrakError(
            f"expected four 0/1 characters in an l readback, got {body!r}", raw=reply.raw
        )
    return tuple(k + 1 for k, c in enumerate(body) if c == "1")


def parse_hemisphere_reply(reply: FastrakReply) -> tuple[float, float, float]:
    """Vector of an ``H<n>`` readback: 3 × ``Sxx.xxx`` (26-byte record), sheet §4.7."""
    _expect_reply(reply, "H")
    body = reply.payload
    if len(body) != 21:
        raise FastrakError(
            f"expected 3 x 7-character fields in an H readback, got {body!r}", raw=reply.raw
        )
    try:
        a, b, c = (parse_ascii_number(body[k : k + 7]) for k in (0, 7, 14))
    except ValueError as exc:
        raise FastrakError(f"H readback: {exc}", raw=reply.raw) from None
    return (a, b, c)


_ERROR_CODE = re.compile(r"EC\s*(-?\d+)")


def command_error_from_reply(reply: FastrakReply) -> FastrakCommandError:
    """The FastrakCommandError of an ``E`` record: ``*ERROR*`` + the command echoed +
    ``*ERROR* EC`` + code + ``*PS``/``*FL``/``*ST`` (sheet §4.7). The exact spacing is
    unconfirmed, so the code is found by pattern."""
    text = reply.payload.decode("ascii", errors="replace")
    m = _ERROR_CODE.search(text)
    code = int(m.group(1)) if m else None
    command = text
    if text.startswith("*ERROR*"):
        rest = text[len("*ERROR*") :]
        command = rest.split("*ERROR*", 1)[0].strip()
    meaning = {
        -1: "required field missing",
        -2: "non-numeric",
        -3: "out of range",
        -4: "frequency not configured",
        -5: "buffer limits exceeded",
        -99: "undefined command",
    }.get(code if code is not None else 0, "unknown error")
    return FastrakCommandError(
        f"the tracker rejected command {command!r}: error {code} ({meaning})",
        code=code,
        command=command,
        raw=reply.raw,
    )


# -- conversion ------------------------------------------------------------------------------


def record_position_m(record: FastrakRecord) -> tuple[float, float, float]:
    """The receiver's position in the transmitter frame in metres (×0.0254 for inches,
    ×0.01 for centimetres). Raises FastrakRecordError without item 2."""
    if record.position is None:
        raise FastrakRecordError(
            "expected a position (item 2) in the record to make a pose, got none",
            raw=record.raw,
            station=record.station,
        )
    s = METRES_PER_UNIT[record.units]
    x, y, z = record.position
    return (x * s, y * s, z * s)


def record_quaternion(record: FastrakRecord) -> tuple[float, float, float, float]:
    """Unit quaternion [w, x, y, z] rotating receiver vectors into the transmitter frame.

    Item 11 is used when present (renormalised; its 4 ASCII decimals leave |q| ≈ 1 ± 1e-4),
    else the Euler angles of item 4 through R = Rz(az)·Ry(el)·Rx(roll) (sheet §5.2), which
    is `quaternion_from_euler_zyx(az, el, roll)`; both are well defined at elevation ±90°.
    Raises FastrakRecordError when the record has neither.
    """
    try:
        if record.quaternion is not None:
            q = normalize_quaternion(record.quaternion, "record.quaternion")
        elif record.euler is not None:
            q = quaternion_from_euler_zyx(*record.euler)
        else:
            raise FastrakRecordError(
                "expected Euler angles (item 4) or a quaternion (item 11) in the record to "
                "make a pose, got neither",
                raw=record.raw,
                station=record.station,
            )
    except InputError as exc:
        raise FastrakRecordError(str(exc), raw=record.raw, station=record.station) from None
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def sensor_pose(record: FastrakRecord) -> Pose:
    """transmitter_from_sensor: the receiver's pose in the transmitter frame (+X forward,
    +Y right, +Z down), metres; it maps sensor-frame coordinates to transmitter-frame
    coordinates (p_tx = R·p_sensor + t)."""
    return Pose.from_values(record_position_m(record), record_quaternion(record), "record")
