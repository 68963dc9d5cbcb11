"""The stream wire protocol: round trips of every message and validation that names the
bad field."""

from __future__ import annotations

import math

import msgpack
import pytest

from andon import protocol as p
from andon.engine.geometry import Pose

JPEG = b"\xff\xd8\xff\xe0" + b"\x00" * 16
POSE = Pose.from_values([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0])
VIEW = p.ViewSpec("left", 40.0, 41.0, 23.5, 17.5, 48, 36)


def _frame_dict(**view: object) -> dict[str, object]:
    v: dict[str, object] = {
        "name": "left",
        "pose": {"position": [0.0, 0.0, 1.0], "quaternion": [1.0, 0.0, 0.0, 0.0]},
        "jpeg": JPEG,
    }
    v.update(view)
    return {"type": "frame", "seq": 3, "capture_time": 12.5, "views": [v]}


def _decode(d: dict[str, object]) -> p.Message:
    return p.decode(msgpack.packb(d, use_bin_type=True))


def _error(d: dict[str, object]) -> p.ProtocolError:
    with pytest.raises(p.ProtocolError) as info:
        _decode(d)
    return info.value


def test_protocol_version_is_an_integer_constant() -> None:
    assert isinstance(p.PROTOCOL_VERSION, int) and p.PROTOCOL_VERSION >= 1


@pytest.mark.parametrize(
    "message",
    [
        p.Hello(role="hmd", rig="stereo", codec=p.Codec(75), max_in_flight=3, token="t"),
        p.Hello(role="observer", views=(VIEW,)),
        p.Welcome("s1", "demo", 4, (VIEW,), 2, {"max_frame_bytes": 1024, "bad_window_s": 10.0}),
        p.Frame(9, 1.25, (p.FrameView("left", POSE, JPEG, 1.5), p.FrameView("right", POSE, JPEG))),
        p.Relit(9, 1.25, 4, (p.RelitImage("left", JPEG),), p.Timings(1.0, 2.0, 3.0, 4.0)),
        p.Dropped(9, p.SUPERSEDED),
        p.Error(p.BAD_JPEG, "expected a JPEG, got junk", "views[0].jpeg", 9),
        p.Error(p.BAD_MESSAGE, "expected a map, got str"),
    ],
)
def test_every_message_round_trips(message: p.Message) -> None:
    back = p.decode(p.encode(message))
    assert type(back) is type(message)
    if isinstance(message, p.Frame):
        assert isinstance(back, p.Frame)
        assert back.seq == message.seq and back.capture_time == message.capture_time
        for a, b in zip(back.views, message.views, strict=True):
            assert (a.name, a.jpeg, a.exposure) == (b.name, b.jpeg, b.exposure)
            assert a.pose.position.tolist() == b.pose.position.tolist()
            assert a.pose.quaternion.tolist() == b.pose.quaternion.tolist()
    else:
        assert back == message


def test_wire_is_a_msgpack_map_with_a_type() -> None:
    raw = msgpack.unpackb(p.encode(p.Dropped(4, p.BUSY)))
    assert raw == {"type": "dropped", "seq": 4, "reason": "busy"}


def test_small_quaternion_drift_is_renormalised() -> None:
    m = _decode(_frame_dict(pose={"position": [0, 0, 1], "quaternion": [1.0005, 0, 0, 0]}))
    assert isinstance(m, p.Frame)
    assert math.isclose(float(sum(q * q for q in m.views[0].pose.quaternion)), 1.0)


def test_non_unit_quaternion_is_refused_naming_the_field() -> None:
    err = _error(_frame_dict(pose={"position": [0, 0, 1], "quaternion": [1.01, 0, 0, 0]}))
    assert err.code == p.BAD_POSE
    assert err.field == "views[0].pose.quaternion"
    assert "unit quaternion" in err.message and "1.01" in err.message


def test_nan_position_is_refused_naming_the_field() -> None:
    err = _error(_frame_dict(pose={"position": [0, float("nan"), 1], "quaternion": [1, 0, 0, 0]}))
    assert err.code == p.BAD_POSE
    assert err.field == "views[0].pose.position"
    assert "finite" in err.message


def test_position_past_the_coordinate_bound_is_refused_naming_the_field() -> None:
    """Finite but past ±1e7 m (float32 would overflow into a NaN frame far beyond)."""
    err = _error(_frame_dict(pose={"position": [0, 1e300, 1], "quaternion": [1, 0, 0, 0]}))
    assert err.code == p.BAD_POSE
    assert err.field == "views[0].pose.position"
    assert "within ±1e+07 m" in err.message
    ok = _decode(_frame_dict(pose={"position": [1e4, 0, 1], "quaternion": [1, 0, 0, 0]}))
    assert isinstance(ok, p.Frame)  # a scene 10 km out (DESIGN.md §4) streams


def test_short_position_is_refused() -> None:
    err = _error(_frame_dict(pose={"position": [0, 1], "quaternion": [1, 0, 0, 0]}))
    assert err.field == "views[0].pose.position"
    assert "expected 3 to 3 items, got 2" in err.message


def test_non_jpeg_bytes_are_refused() -> None:
    err = _error(_frame_dict(jpeg=b"\x89PNG\r\n"))
    assert err.code == p.BAD_JPEG and err.field == "views[0].jpeg"
    assert "expected JPEG data" in err.message and "89 50 4e" in err.message


def test_jpeg_must_be_bytes() -> None:
    err = _error(_frame_dict(jpeg="not bytes"))
    assert err.field == "views[0].jpeg" and "got str" in err.message


def test_exposure_must_be_positive() -> None:
    err = _error(_frame_dict(exposure=0.0))
    assert err.field == "views[0].exposure" and "> 0" in err.message


def test_duplicate_view_names_are_refused() -> None:
    d = _frame_dict()
    views = d["views"]
    assert isinstance(views, list)
    d["views"] = views * 2
    err = _error(d)
    assert err.code == p.VIEW_MISMATCH and err.field == "views[1].name"


def test_missing_and_mistyped_fields_are_named() -> None:
    d = _frame_dict()
    del d["seq"]
    assert _error(d).field == "seq"
    d = _frame_dict()
    d["capture_time"] = "soon"
    err = _error(d)
    assert err.field == "capture_time" and "expected a number, got str" in err.message
    d = _frame_dict()
    d["seq"] = -1
    assert _error(d).field == "seq"
    d = _frame_dict()
    d["views"] = []
    assert "expected 1 to" in _error(d).message


def test_garbage_bytes_and_unknown_types_are_refused() -> None:
    with pytest.raises(p.ProtocolError) as info:
        p.decode(b"\xc1\xc1\xc1")
    assert info.value.code == p.BAD_MESSAGE
    with pytest.raises(p.ProtocolError) as info:
        p.decode(msgpack.packb([1, 2, 3]))
    assert "expected a msgpack map, got list" in info.value.message
    err = _error({"type": "teleport"})
    assert err.field == "type" and "'teleport'" in err.message


def test_hello_needs_exactly_one_of_rig_and_views() -> None:
    base = {"type": "hello", "protocol": p.PROTOCOL_VERSION}
    assert "neither" in _error(dict(base)).message
    both = {**base, "rig": "stereo", "views": [VIEW.to_wire()]}
    assert "both" in _error(both).message


def test_hello_refuses_another_protocol_version() -> None:
    err = _error({"type": "hello", "protocol": p.PROTOCOL_VERSION + 1, "rig": "x"})
    assert err.code == p.UNSUPPORTED_VERSION
    assert f"expected protocol {p.PROTOCOL_VERSION}, got {p.PROTOCOL_VERSION + 1}" in err.message


def test_hello_validates_role_codec_and_in_flight() -> None:
    base = {"type": "hello", "protocol": p.PROTOCOL_VERSION, "rig": "r"}
    assert _error({**base, "role": "spy"}).field == "role"
    assert _error({**base, "codec": {"jpeg_quality": 0}}).field == "codec.jpeg_quality"
    assert _error({**base, "codec": {"format": "png"}}).field == "codec.format"
    assert _error({**base, "max_in_flight": 99}).field == "max_in_flight"


def test_inline_view_intrinsics_are_validated() -> None:
    bad = VIEW.to_wire()
    bad["intrinsics"] = {"fx": -1.0, "fy": 1.0, "cx": 0.0, "cy": 0.0}
    err = _error({"type": "hello", "protocol": p.PROTOCOL_VERSION, "views": [bad]})
    assert err.field == "views[0].intrinsics.fx" and "> 0" in err.message
    bad = VIEW.to_wire()
    bad["width"] = 0
    err = _error({"type": "hello", "protocol": p.PROTOCOL_VERSION, "views": [bad]})
    assert err.field == "views[0].width"


def test_view_spec_gives_engine_intrinsics() -> None:
    intr = VIEW.intrinsics()
    assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height) == (
        40.0,
        41.0,
        23.5,
        17.5,
        48,
        36,
    )


def test_peek_seq_reads_the_sequence_of_a_refused_frame() -> None:
    raw = msgpack.packb(_frame_dict(jpeg=b"nope"), use_bin_type=True)
    assert p.peek_seq(raw) == 3
    assert p.peek_seq(b"\xc1") is None


def test_error_of_a_protocol_error_keeps_code_field_and_seq() -> None:
    exc = p.ProtocolError(p.BAD_POSE, "expected finite numbers, got [nan]", "views[0].pose")
    assert p.Error.of(exc, 5) == p.Error(p.BAD_POSE, exc.message, "views[0].pose", 5)
    assert str(exc) == "views[0].pose: expected finite numbers, got [nan]"
