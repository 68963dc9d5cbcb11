"""The FASTRAK driver: record parsing and framing (pure), pose conversion, and the driver
against the pty simulator (formats, modes, garbage, dropped bytes, unplug/replug)."""

from __future__ import annotations

import math
import os
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import serial

from andon.client.fastrak import (
    FastrakConfig,
    FastrakConnected,
    FastrakDisconnected,
    FastrakInitError,
    FastrakTimeout,
    FastrakTracker,
    TrackerEvent,
    command_sequence,
    open_port,
)
from andon.client.fastrak_records import (
    FastrakCommandError,
    FastrakConfigError,
    FastrakFrameError,
    FastrakFramer,
    FastrakRecord,
    FastrakRecordError,
    FastrakReply,
    RecordFormat,
    command_error_from_reply,
    parse_hemisphere_reply,
    parse_items,
    parse_output_list_reply,
    parse_record,
    parse_station_state_reply,
    parse_system_status,
    record_position_m,
    record_quaternion,
    sensor_pose,
    status_message,
)
from andon.client.fastrak_sim import (
    FastrakSimulator,
    SentRecord,
    SimState,
    encode_record,
    fastrak_quaternion,
)
from andon.engine.geometry import quaternion_from_euler_zyx, quaternion_to_matrix

pytestmark = pytest.mark.timeout(10)

TV01 = b"01   12.34  -5.67   8.90  45.00 -10.50 179.99\r\n"
TV06 = b"01   30.48 -15.24   0.00 0.7071 0.0000 0.0000 0.7071\r\n"
TV08 = (
    b"01 \x00\x00HA\x00\x00P\xc0\x00\x00\xf0A\x00\x00\x00?\x00\x00\x00?\x00\x00\x00?\x00\x00\x00? "
)
BOARDLAB = b"01   -24.74  14.23  16.78   0.5225-0.7601-0.2656 0.2805\r\n"


# -- records -------------------------------------------------------------------------------


def test_tv01_ascii_default_list() -> None:
    rec = parse_record(TV01, RecordFormat((2, 4, 1)), 5.0)
    assert (rec.station, rec.status, rec.units, rec.received_time) == (1, " ", "in", 5.0)
    assert rec.position == (12.34, -5.67, 8.90)
    assert rec.euler == (45.00, -10.50, 179.99)
    assert rec.quaternion is None
    q = record_quaternion(rec)
    assert q == pytest.approx((0.03494, -0.92001, -0.38107, -0.08457), abs=1e-5)
    x_axis = quaternion_to_matrix(q)[:, 0]
    assert x_axis == pytest.approx([0.6953, 0.6953, 0.1822], abs=1e-4)


def test_tv06_ascii_quaternion_in_centimetres() -> None:
    rec = parse_record(TV06, RecordFormat((2, 11, 1), units="cm"))
    assert rec.position == (30.48, -15.24, 0.0)
    assert rec.quaternion == (0.7071, 0.0, 0.0, 0.7071)
    assert record_position_m(rec) == pytest.approx((0.3048, -0.1524, 0.0), abs=1e-12)
    q = record_quaternion(rec)
    assert math.sqrt(sum(v * v for v in q)) == pytest.approx(1.0, abs=1e-12)
    # az = 90: the receiver's x axis points to the transmitter's +Y (right)
    assert quaternion_to_matrix(q)[:, 0] == pytest.approx([0.0, 1.0, 0.0], abs=1e-4)


def test_tv08_binary_vrpn_list() -> None:
    fmt = RecordFormat((2, 11, 0), binary=True)
    assert fmt.length == len(TV08) == 32
    rec = parse_record(TV08, fmt)
    assert rec.position == (12.5, -3.25, 30.0)
    assert rec.quaternion == (0.5, 0.5, 0.5, 0.5)
    assert record_position_m(rec) == pytest.approx((0.3175, -0.08255, 0.762), abs=1e-12)
    # az = 90, el = 0, roll = 90: R = [[0,0,1],[1,0,0],[0,1,0]]
    r = quaternion_to_matrix(record_quaternion(rec))
    assert r == pytest.approx(np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]]), abs=1e-7)
    assert r == pytest.approx(quaternion_to_matrix(quaternion_from_euler_zyx(90, 0, 90)), abs=1e-7)


def test_touching_ascii_fields_are_parsed_by_column() -> None:
    rec = parse_record(BOARDLAB, RecordFormat((0, 2, 0, 0, 11, 1), units="cm"))
    assert rec.position == (-24.74, 14.23, 16.78)
    assert rec.quaternion == (0.5225, -0.7601, -0.2656, 0.2805)


@pytest.mark.parametrize(
    ("items", "ascii_len", "binary_len"),
    [
        ((2, 4, 1), 47, 29),
        ((2, 11, 1), 54, 33),
        ((2, 11, 0), 53, 32),
        ((0, 2, 0, 0, 11, 1), 57, 36),
        ((2, 4, 11, 1), 75, 45),
    ],
)
def test_record_lengths_match_the_sheet(
    items: tuple[int, ...], ascii_len: int, binary_len: int
) -> None:
    assert RecordFormat(items).length == ascii_len
    assert RecordFormat(items, binary=True).length == binary_len


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("2,16,1", "expected output items from"),
        ("2,4", "end with item 0"),
        ("2,4,4,1", "item 4 at most once"),
        ("2;4;1", "comma-separated"),
        ("", "comma-separated"),
    ],
)
def test_bad_output_lists_are_rejected(text: str, match: str) -> None:
    with pytest.raises(FastrakConfigError, match=match):
        parse_items(text)


def test_sign_separated_from_digits_and_negative_zero() -> None:
    rec = parse_record(b"01 -  1.00  -0.00 +12.50  -.500   0.00   0.00\r\n", RecordFormat())
    assert rec.position == (-1.0, 0.0, 12.5)
    assert rec.euler == (-0.5, 0.0, 0.0)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (TV01.replace(b" 8.90", b" 8.9x"), "expected a number in item 2 at bytes 17-23"),
        (TV01.replace(b"-10.50", b" 95.00"), "elevation in \\[-90, 90\\]"),
        (TV01.replace(b"179.99", b"181.00"), "azimuth and roll in \\[-180, 180\\]"),
        (TV01.replace(b"   12.34", b"  1234.5"), r"expected \|position\| <= 1000 in"),
        (TV01[:-2] + b"\n\r", "expected CR LF"),
        (TV01.replace(b"01 ", b"05 ", 1), "expected a station"),
        (TV01.replace(b"01 ", b"01#", 1), "expected a status"),
        (TV01[:-1], "expected a 47-byte ascii record"),
        (TV01.replace(b"  12.34", b"    nan"), "expected a number"),
    ],
)
def test_invalid_ascii_records_are_rejected(data: bytes, match: str) -> None:
    with pytest.raises(FastrakRecordError, match=match) as info:
        parse_record(data, RecordFormat())
    assert info.value.raw == data


def test_invalid_binary_values_are_rejected() -> None:
    fmt = RecordFormat((2, 4, 1), binary=True)

    def rec(pos: tuple[float, ...], eul: tuple[float, ...]) -> bytes:
        return b"01 " + struct.pack("<6f", *pos, *eul) + b"\r\n"

    assert parse_record(rec((1, 2, 3), (10, 20, 30)), fmt).euler == (10.0, 20.0, 30.0)
    with pytest.raises(FastrakRecordError, match="finite position"):
        parse_record(rec((math.nan, 2, 3), (10, 20, 30)), fmt)
    with pytest.raises(FastrakRecordError, match="finite euler"):
        parse_record(rec((1, 2, 3), (10, math.inf, 30)), fmt)
    with pytest.raises(FastrakRecordError, match="position"):
        parse_record(rec((1e6, 2, 3), (10, 20, 30)), fmt)
    q = b"01 " + struct.pack("<3f4f", 1, 2, 3, 0.9, 0.0, 0.0, 0.0) + b"\r\n"
    with pytest.raises(FastrakRecordError, match=r"unit quaternion .* got \|q\| = 0.9"):
        parse_record(q, RecordFormat((2, 11, 1), binary=True))


def test_hand_built_records_are_validated() -> None:
    with pytest.raises(FastrakRecordError, match="finite position"):
        FastrakRecord(1, " ", (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0), None, 0.0)
    with pytest.raises(FastrakRecordError, match="elevation"):
        FastrakRecord(1, " ", (0.0, 0.0, 0.0), (0.0, -90.5, 0.0), None, 0.0)
    with pytest.raises(FastrakRecordError, match="station 1-4"):
        FastrakRecord(5, " ", (0.0, 0.0, 0.0), None, None, 0.0)


def test_status_characters_are_surfaced() -> None:
    rec = parse_record(TV01.replace(b"01 ", b"01x", 1), RecordFormat())
    assert (rec.status, rec.status_ok, rec.flagged) == ("x", False, True)
    assert rec.status_message == "BIT 120 'x': receiver out of motion box"
    assert rec.to_json()["status_message"] == rec.status_message
    assert status_message(" ") is None
    assert status_message("y") == "BIT 121 'y': Euler angles outside the angular envelope"
    assert status_message("C") == "BIT 67 'C': transmitter/receiver linearity error"
    letter = parse_record(TV01.replace(b"01 ", b"01B", 1), RecordFormat())
    assert (letter.status_ok, letter.flagged) == (False, False)


# -- replies -------------------------------------------------------------------------------


def _reply(raw: bytes) -> FastrakReply:
    events = FastrakFramer(RecordFormat()).feed(raw, 1.0)
    assert len(events) == 1 and isinstance(events[0], FastrakReply), events
    return events[0]


def test_readback_records_tv15() -> None:
    assert parse_output_list_reply(_reply(b"21O 2 4 1\r\n")) == (2, 4, 1)
    assert parse_output_list_reply(_reply(b"21O 21116 0\r\n")) == (2, 11, 16, 0)
    assert parse_station_state_reply(_reply(b"21l1100\r\n")) == (1, 2)
    assert parse_hemisphere_reply(_reply(b"22H  0.000  0.000  1.000\r\n")) == (0.0, 0.0, 1.0)


def test_status_record_flags_are_decoded_as_hex() -> None:
    raw = b"21S3FA    F33    4.00" + b"ANDON FASTRAK SIMULATOR".ljust(32) + b"\r\n"
    assert len(raw) == 55
    st = parse_system_status(_reply(raw))
    assert (st.flags, st.binary, st.centimetres, st.compensation, st.continuous) == (
        0x3FA,
        False,
        True,
        False,
        True,
    )
    assert (st.bit_error, st.sensor_map, st.version, st.units) == (None, "3", "4.00", "cm")
    assert st.system_id == "ANDON FASTRAK SIMULATOR"
    bad = parse_system_status(_reply(raw.replace(b"3FA   ", b"3F0 12")))
    assert bad.bit_error == 12 and bad.flags == 0x3F0


def test_command_error_record() -> None:
    err = command_error_from_reply(
        _reply(b"2 E*ERROR* O5,2,4,1 *ERROR* EC -3 *PS 2 *FL 1 *ST 4\r\n")
    )
    assert isinstance(err, FastrakCommandError)
    assert (err.code, err.command) == (-3, "O5,2,4,1")
    assert "out of range" in err.message


# -- framing -------------------------------------------------------------------------------


def _stream(n: int, fmt: RecordFormat, stations: tuple[int, ...] = (1,)) -> list[bytes]:
    out = []
    for k in range(n):
        for s in stations:
            out.append(
                encode_record(
                    s,
                    fmt.items,
                    binary=fmt.binary,
                    position=(10.0 + 0.37 * k, -5.0 + 0.11 * s, 20.0 - 0.5 * k),
                    euler=(-170.0 + 13.0 * k % 340, -85.0 + 7.0 * k % 170, 160.0 - 11.0 * k % 320),
                )
            )
    return out


def _split(events: Sequence[TrackerEvent]) -> tuple[list[FastrakRecord], list[FastrakFrameError]]:
    recs = [e for e in events if isinstance(e, FastrakRecord)]
    errs = [e for e in events if isinstance(e, FastrakFrameError)]
    assert len(recs) + len(errs) == len(events), events
    return recs, errs


@pytest.mark.parametrize("binary", [False, True])
def test_byte_by_byte_feeding_gives_the_same_records(binary: bool) -> None:
    fmt = RecordFormat((2, 4, 11, 1), binary=binary)
    recs = _stream(12, fmt, (1, 2))
    framer = FastrakFramer(fmt, (1, 2))
    events: list[TrackerEvent] = []
    for i, b in enumerate(b"".join(recs)):
        events += framer.feed(bytes([b]), float(i))
    got, errs = _split(events)
    assert errs == []
    assert [r.raw for r in got] == recs
    # the time of a record is the time its first byte was read
    starts = np.cumsum([0] + [len(r) for r in recs[:-1]])
    assert [r.received_time for r in got] == [float(s) for s in starts]


@pytest.mark.parametrize("binary", [False, True])
def test_garbage_and_a_dropped_byte_lose_only_the_broken_record(binary: bool) -> None:
    fmt = RecordFormat((2, 4, 1), binary=binary)
    recs = _stream(10, fmt)
    garbage = b"\x00\xffjunk01 12.3\r\n\x13\x11" + b"01 " + b"02 "
    broken = recs[6][:9] + recs[6][10:]
    stream = b"".join(recs[:3]) + garbage + b"".join(recs[3:6]) + broken + b"".join(recs[7:])
    framer = FastrakFramer(fmt, (1,))
    events: list[TrackerEvent] = []
    for k in range(0, len(stream), 7):  # odd chunking on purpose
        events += framer.feed(stream[k : k + 7], float(k))
    got, errs = _split(events)
    assert [r.raw for r in got] == recs[:6] + recs[7:]
    assert [e.raw for e in errs] == [garbage, broken]
    assert framer.pending == 0


def test_random_binary_garbage_never_becomes_a_pose() -> None:
    fmt = RecordFormat((2, 4, 1), binary=True)
    rng = np.random.default_rng(7)
    recs = _stream(200, fmt)
    parts: list[bytes] = []
    expected: list[bytes] = []
    for k, r in enumerate(recs):
        if k % 3 == 0:
            parts.append(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8).tobytes())
        if k % 17 == 5:
            cut = int(rng.integers(3, len(r)))
            parts.append(r[:cut] + r[cut + 1 :])  # a dropped byte
        else:
            parts.append(r)
            expected.append(r)
    # a float whose bytes look like a header (sheet TV-11) inside garbage
    parts.insert(4, struct.pack("<f", 10.0120087) + b"\x00" * 20)
    stream = b"".join(parts)
    events = FastrakFramer(fmt).feed(stream, 0.0)
    got, errs = _split(events)
    assert [r.raw for r in got] == expected
    assert sum(len(e.raw) for e in errs) == len(stream) - sum(len(r) for r in expected)


def test_replies_between_records_and_flush() -> None:
    fmt = RecordFormat()
    framer = FastrakFramer(fmt)
    ev = framer.feed(TV01 + b"21O 2 4 1\r\n" + TV01[:20], 2.0)
    assert [type(e) for e in ev] == [FastrakRecord, FastrakReply]
    flushed = framer.flush()
    assert len(flushed) == 1 and isinstance(flushed[0], FastrakFrameError)
    assert flushed[0].raw == TV01[:20]
    assert "stream stopped" in flushed[0].message


def test_other_stations_are_garbage_to_the_framer() -> None:
    fmt = RecordFormat()
    r2 = TV01.replace(b"01 ", b"02 ", 1)
    got, errs = _split(FastrakFramer(fmt, (1,)).feed(TV01 + r2 + TV01, 0.0))
    assert [r.station for r in got] == [1, 1]
    assert [e.raw for e in errs] == [r2]


# -- orientation and frames ------------------------------------------------------------------


def _r(az: float, el: float, roll: float) -> np.ndarray:
    rec = FastrakRecord(1, " ", (0.0, 0.0, 0.0), (az, el, roll), None, 0.0)
    return quaternion_to_matrix(record_quaternion(rec))


def test_euler_axes_follow_the_manual() -> None:
    # az = +90: clockwise seen from above (Z down) turns the x axis to +Y
    assert _r(90, 0, 0)[:, 0] == pytest.approx([0, 1, 0], abs=1e-12)
    # el = +90 points the x axis up, which is −Z in the z-down transmitter frame
    assert _r(0, 90, 0)[:, 0] == pytest.approx([0, 0, -1], abs=1e-12)
    # roll = +90 (clockwise seen from behind) turns the y axis (right) to +Z (down)
    assert _r(0, 0, 90)[:, 1] == pytest.approx([0, 0, 1], abs=1e-12)


def _attitude_matrix(az: float, el: float, roll: float) -> np.ndarray:
    """The manual's attitude matrix, column by column (sheet §5.2)."""
    a, e, r = np.radians([az, el, roll])
    ca, sa, ce, se, cr, sr = np.cos(a), np.sin(a), np.cos(e), np.sin(e), np.cos(r), np.sin(r)
    x = [ca * ce, sa * ce, -se]
    y = [ca * se * sr - sa * cr, ca * cr + sa * se * sr, ce * sr]
    z = [ca * se * cr + sa * sr, sa * se * cr - ca * sr, ce * cr]
    return np.column_stack([x, y, z])


def test_euler_conversion_matches_the_attitude_matrix_and_the_sheet_quaternion() -> None:
    rng = np.random.default_rng(3)
    for az, el, roll in zip(
        rng.uniform(-180, 180, 200),
        rng.uniform(-90, 90, 200),
        rng.uniform(-180, 180, 200),
        strict=True,
    ):
        m = _attitude_matrix(az, el, roll)
        assert _r(az, el, roll) == pytest.approx(m, abs=1e-12)
        assert quaternion_to_matrix(fastrak_quaternion(az, el, roll)) == pytest.approx(m, abs=1e-12)


@pytest.mark.parametrize("el", [90.0, -90.0])
def test_gimbal_lock_gives_a_unit_quaternion(el: float) -> None:
    q = record_quaternion(FastrakRecord(1, " ", (0.0, 0.0, 0.0), (30.0, el, 10.0), None, 0.0))
    assert math.sqrt(sum(v * v for v in q)) == pytest.approx(1.0, abs=1e-12)
    # at +90 only az − roll matters, at −90 only az + roll (sheet §5.2)
    other = (50.0, 30.0) if el > 0 else (50.0, -10.0)
    assert _r(30.0, el, 10.0) == pytest.approx(_r(other[0], el, other[1]), abs=1e-12)


def test_records_without_orientation_or_position_make_no_pose() -> None:
    with pytest.raises(FastrakRecordError, match=r"Euler angles .* or a quaternion"):
        sensor_pose(FastrakRecord(1, " ", (1.0, 2.0, 3.0), None, None, 0.0))
    with pytest.raises(FastrakRecordError, match="expected a position"):
        sensor_pose(FastrakRecord(1, " ", None, (1.0, 2.0, 3.0), None, 0.0))


def test_sensor_pose_in_inches_and_centimetres() -> None:
    inch = sensor_pose(FastrakRecord(1, " ", (10.0, -20.0, 5.0), (0.0, 0.0, 0.0), None, 0.0))
    cm = sensor_pose(FastrakRecord(1, " ", (10.0, -20.0, 5.0), (0.0, 0.0, 0.0), None, 0.0, "cm"))
    assert inch.position == pytest.approx([0.254, -0.508, 0.127], abs=1e-12)
    assert cm.position == pytest.approx([0.1, -0.2, 0.05], abs=1e-12)


# -- the driver against the simulator ------------------------------------------------------


@pytest.fixture
def make_sim(tmp_path: Path) -> Iterator[Callable[..., FastrakSimulator]]:
    sims: list[FastrakSimulator] = []

    def make(**kw: object) -> FastrakSimulator:
        sim = FastrakSimulator(tmp_path / f"ttyFASTRAK{len(sims)}", **kw)  # type: ignore[arg-type]
        sims.append(sim)
        sim.start()
        return sim

    yield make
    for sim in sims:
        sim.stop()


def fast(port: str, **kw: object) -> FastrakConfig:
    """A config with the init pauses shortened for the simulator."""
    base = FastrakConfig(
        port,
        settle_s=0.01,
        command_pause_s=0.0,
        reply_timeout_s=1.0,
        reset_wait_s=0.05,
        read_timeout_s=0.5,
        backoff_initial_s=0.02,
        backoff_max_s=0.1,
    )
    return replace(base, **kw)  # type: ignore[arg-type]


def _check_against_sent(got: list[FastrakRecord], sent: list[SentRecord]) -> None:
    """Each record received is a record the simulator wrote, in order, with its values."""
    assert got, "no records"
    by_data = [s.data for s in sent]
    start = by_data.index(got[0].raw)
    for rec, s in zip(got, sent[start:], strict=False):
        assert rec.raw == s.data
        assert (rec.station, rec.status, rec.units) == (s.station, s.status, s.units)
        tol_pos = 1e-6 * 50 if s.binary else 0.005 + 1e-9
        tol_q = 1e-6 if s.binary else 5e-5 + 1e-9
        if rec.position is not None:
            assert rec.position == pytest.approx(s.position, abs=tol_pos)
        if rec.euler is not None:
            assert rec.euler == pytest.approx(s.euler, abs=tol_pos * 4)
        if rec.quaternion is not None:
            assert rec.quaternion == pytest.approx(s.quaternion, abs=tol_q)


@pytest.mark.parametrize("units", ["in", "cm"])
@pytest.mark.parametrize("stations", [(1,), (1, 2)])
@pytest.mark.parametrize(
    ("binary", "items"),
    [(False, (2, 4, 1)), (False, (2, 11, 1)), (True, (2, 4, 1)), (True, (2, 11, 0))],
    ids=["ascii-euler", "ascii-quaternion", "binary-euler", "binary-quaternion"],
)
def test_every_record_format_streams(
    make_sim: Callable[..., FastrakSimulator],
    units: str,
    stations: tuple[int, ...],
    binary: bool,
    items: tuple[int, ...],
) -> None:
    sim = make_sim(receivers=(1, 2))
    cfg = fast(sim.port, units=units, stations=stations, binary=binary, items=items)
    with FastrakTracker(cfg) as tr:
        got = [tr.next_record(2.0) for _ in range(4 * len(stations))]
        assert tr.stats.frame_errors == 0
    _check_against_sent(got, sim.sent_records())
    assert [r.station for r in got] == [r.station for r in got[: len(stations)]] * 4
    assert sorted({r.station for r in got}) == list(stations)
    assert all((r.euler is not None) == (4 in items) for r in got)
    assert all((r.quaternion is not None) == (11 in items) for r in got)
    assert all(r.units == units for r in got)


def test_init_commands_arrive_in_the_expected_order(
    make_sim: Callable[..., FastrakSimulator],
) -> None:
    sim = make_sim(receivers=(1, 2))
    cfg = fast(sim.port, stations=(1, 2), units="cm", items=(2, 11, 1), binary=True)
    cfg = replace(cfg, hemisphere=(0.0, 0.0, 1.0))
    with FastrakTracker(cfg) as tr:
        tr.next_record(2.0)
        sent = tr.init_commands
    expected = [
        b"c", b"F", b"S", b"u",
        b"l1,1", b"R1", b"b1", b"H1,0,0,1", b"O1,2,11,1",
        b"l2,1", b"R2", b"b2", b"H2,0,0,1", b"O2,2,11,1",
        b"l3,0", b"l4,0",
        b"O1", b"H1", b"O2", b"H2", b"l1", b"S", b"f", b"C",
    ]  # fmt: skip
    assert [c.rstrip(b"\r") for c in sent] == expected
    assert sim.wait_until(lambda: len(sim.commands) > len(expected), 2.0)
    log = sim.command_log()
    assert log[: len(expected)] == expected
    assert log[len(expected) :] == [b"c"]  # leaving the block stops continuous output
    assert command_sequence(cfg)[0] == b"u"
    assert sim.state.hemisphere[1] == (0.0, 0.0, 1.0)
    assert tr.system_status is not None and tr.system_status.units == "cm"


def test_polled_mode_answers_each_poll(make_sim: Callable[..., FastrakSimulator]) -> None:
    sim = make_sim(receivers=(1, 2))
    cfg = fast(sim.port, stations=(1, 2), continuous=False)
    with FastrakTracker(cfg) as tr:
        cycles = [tr.poll(timeout=1.0) for _ in range(3)]
        assert tr.get(timeout=0.0) is not None  # records also went to the queue
        n_sent = len(sim.sent_records())
        time.sleep(0.05)  # unpolled, the unit stays silent
        assert len(sim.sent_records()) == n_sent == 6
    assert [sorted(c) for c in cycles] == [[1, 2]] * 3
    assert cycles[0][1].raw != cycles[1][1].raw
    assert sim.command_log().count(b"P") == 3
    assert b"C" not in sim.command_log()


def test_driver_resynchronises_on_the_simulator(
    make_sim: Callable[..., FastrakSimulator],
) -> None:
    sim = make_sim(receivers=(1, 2))
    events: list[TrackerEvent] = []
    lock = threading.Lock()

    def on_event(ev: TrackerEvent) -> None:
        with lock:
            events.append(ev)

    def count(kind: type) -> int:
        with lock:
            return sum(isinstance(e, kind) for e in events)

    cfg = fast(sim.port, stations=(1, 2), binary=True)
    garbage = b"\xfe01 \x00\x00\x00\x13\x11\r\n2"
    with FastrakTracker(cfg, on_event=on_event) as tr:
        tr.next_record(2.0)
        sim.inject_garbage(garbage)  # goes before the next cycle, i.e. before station 1
        sim.drop_byte(station=2, offset=12)  # the next record of station 2
        deadline = time.monotonic() + 3.0
        while count(FastrakFrameError) < 2 or count(FastrakRecord) < 20:
            assert time.monotonic() < deadline, events
            time.sleep(0.01)
    with lock:
        recs = [e for e in events if isinstance(e, FastrakRecord)]
        errs = [e for e in events if isinstance(e, FastrakFrameError)]
    sent = sim.sent_records()
    broken = [s for s in sent if not s.intact]
    assert len(broken) == 1
    assert [e.raw for e in errs] == [garbage, broken[0].data]
    # every intact record from the first received to the last received arrived
    intact = [s.data for s in sent if s.intact]
    first = intact.index(recs[0].raw)
    assert [r.raw for r in recs] == intact[first : first + len(recs)]


def test_unplug_is_reported_and_the_driver_reconnects(
    make_sim: Callable[..., FastrakSimulator],
) -> None:
    sim = make_sim()
    cfg = fast(sim.port)
    with FastrakTracker(cfg) as tr:
        tr.next_record(2.0)
        n_before = len(sim.command_log())
        sim.unplug()
        ev = tr.get(2.0)
        while ev is not None and not isinstance(ev, FastrakDisconnected):
            ev = tr.get(2.0)
        assert isinstance(ev, FastrakDisconnected)
        assert isinstance(ev.cause, serial.SerialException | OSError)
        with pytest.raises(FastrakDisconnected, match="expected an open port"):
            tr.write(b"P")
        time.sleep(0.15)  # a few failed re-open attempts while unplugged
        sim.replug()
        ev = tr.get(2.0)
        while ev is not None and not isinstance(ev, FastrakConnected):
            ev = tr.get(2.0)
        assert isinstance(ev, FastrakConnected) and ev.attempt >= 2
        rec = tr.next_record(2.0)
        assert rec.received_time > ev.received_time
        assert (tr.stats.disconnects, tr.stats.reconnects) == (1, 1)
    assert sim.wait_until(lambda: sim.commands[-1] == b"c", 2.0)
    again = sim.command_log()[n_before:]
    assert again[:4] == [b"c", b"F", b"S", b"u"]
    assert again[-2:] == [b"C", b"c"]
    assert sim.connections == 2


def test_silence_is_reported_once_then_data_resumes(
    make_sim: Callable[..., FastrakSimulator],
) -> None:
    sim = make_sim()
    with FastrakTracker(fast(sim.port, read_timeout_s=0.2)) as tr:
        tr.next_record(2.0)
        sim.mute()
        t0 = time.monotonic()
        ev = tr.get(2.0)
        while ev is not None and not isinstance(ev, FastrakTimeout):
            ev = tr.get(2.0)
        assert isinstance(ev, FastrakTimeout)
        assert time.monotonic() - t0 < 1.5
        last = tr.latest(1)
        assert last is not None and ev.received_time is not None
        assert ev.received_time - last.received_time >= 0.2  # measured from the last data
        assert ev.timeout_s == 0.2
        sim.mute(False)
        tr.next_record(2.0)
        assert tr.stats.timeouts == 1


def test_status_letters_and_command_errors_reach_the_caller(
    make_sim: Callable[..., FastrakSimulator],
) -> None:
    sim = make_sim()
    with FastrakTracker(fast(sim.port)) as tr:
        sim.set_status(1, "y")
        rec = tr.next_record(2.0)
        while rec.status == " ":
            rec = tr.next_record(2.0)
        assert rec.status == "y" and rec.flagged
        tr.write(b"Z1,2\r")
        ev = tr.get(2.0)
        while ev is not None and not isinstance(ev, FastrakCommandError):
            ev = tr.get(2.0)
        assert isinstance(ev, FastrakCommandError)
        assert (ev.code, ev.command) == (-99, "Z1,2")


def test_listen_only_sends_nothing(make_sim: Callable[..., FastrakSimulator]) -> None:
    state = SimState(continuous=True, centimetres=True)
    state.items[1] = (2, 11, 1)
    sim = make_sim(state=state)
    cfg = fast(sim.port, initialise=False, units="cm", items=(2, 11, 1))
    with FastrakTracker(cfg) as tr:
        recs = [tr.next_record(2.0) for _ in range(3)]
    assert sim.command_log() == []
    assert tr.init_commands == []
    _check_against_sent(recs, sim.sent_records())


def test_init_fails_clearly_when_a_station_has_no_receiver(
    make_sim: Callable[..., FastrakSimulator],
) -> None:
    sim = make_sim(receivers=(1,))
    with pytest.raises(FastrakInitError, match=r"expected active stations \[1, 2\], got \[1\]"):
        FastrakTracker(fast(sim.port, stations=(1, 2))).open()


def test_init_fails_clearly_when_the_unit_is_silent(tmp_path: Path) -> None:
    master, slave = os.openpty()
    try:
        os.set_blocking(master, False)
        cfg = fast(os.ttyname(slave), reply_timeout_s=0.2)
        with pytest.raises(FastrakInitError, match=r"status record \('S'\) within 0.2 s"):
            FastrakTracker(cfg).open()
        written = os.read(master, 4096)
    finally:
        os.close(master)
        os.close(slave)
    # c, F, S, then ^Y and a second try (sheet §3.6)
    assert written == b"cFS\x19cFS"


def test_reset_sends_ctrl_y_first(make_sim: Callable[..., FastrakSimulator]) -> None:
    sim = make_sim(reset_delay_s=0.0)
    with FastrakTracker(fast(sim.port, reset=True, reset_wait_s=0.01)) as tr:
        tr.next_record(2.0)
    assert sim.command_log()[:3] == [b"\x19", b"c", b"F"]


def test_loop_url_with_simulator_bytes() -> None:
    cfg = FastrakConfig("loop://", initialise=False, stations=(1, 2), items=(2, 4, 1))
    data = encode_record(2, (2, 4, 1), binary=False, position=(1, 2, 3), euler=(4, 5, 6))
    with FastrakTracker(cfg) as tr:
        tr.write(data)
        rec = tr.next_record(2.0)
    assert rec.raw == data and rec.station == 2 and rec.euler == (4.0, 5.0, 6.0)


def test_port_settings_and_clean_thread_shutdown(
    make_sim: Callable[..., FastrakSimulator],
) -> None:
    sim = make_sim()
    port = open_port(fast(sim.port))
    try:
        assert (port.baudrate, port.bytesize, port.parity, port.stopbits) == (115200, 8, "N", 1)
        assert (port.xonxoff, port.rtscts, port.dsrdtr) == (False, False, False)
    finally:
        port.close()
    tr = FastrakTracker(fast(sim.port))
    with tr:
        (reader,) = [t for t in threading.enumerate() if t.name.startswith("fastrak-reader")]
        assert not reader.daemon
    assert not reader.is_alive()
    tr.close()  # twice is fine


def test_a_missing_port_fails_to_open(tmp_path: Path) -> None:
    with pytest.raises(serial.SerialException):
        FastrakTracker(fast(str(tmp_path / "nope"))).open()
