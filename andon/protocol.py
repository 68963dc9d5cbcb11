"""The stream wire protocol between an HMD (or observer) client and the relighting service.

Every WebSocket message is one binary msgpack map with a ``type`` key. This module is
shared by the server and the client and imports no web framework: only msgpack, numpy, the
standard library and the engine's geometry and errors. It is written up, field by field, in
``docs/protocol.md``.

Client → server: :class:`Hello` (once, first), then :class:`Frame` messages.
Server → client: :class:`Welcome` (answer to hello), then per frame either :class:`Relit` or
:class:`Dropped`, and :class:`Error` for any message that was refused.

Conventions (DESIGN.md §3): poses are camera-to-world, position in metres and a unit
quaternion [w, x, y, z] (off unit by more than 1e-3 is refused, smaller drift
renormalised); images are JPEG, RGB as a standard decoder gives them; the client's capture
time is in seconds of its own monotonic clock; server durations are in milliseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import msgpack

from andon.engine.errors import InputError
from andon.engine.geometry import Intrinsics, Pose

PROTOCOL_VERSION = 1
"""Bumped on any change a peer of the previous version would misread."""

ROLES = ("hmd", "observer")
Role = Literal["hmd", "observer"]

MAX_VIEWS = 8
"""Most views (cameras) one frame may carry."""
MAX_IN_FLIGHT = 8
"""Upper bound of the per-session frames-in-flight a client may ask for."""
JPEG_MAGIC = b"\xff\xd8\xff"

# error codes (Error.code)
BAD_MESSAGE = "bad_message"
BAD_FIELD = "bad_field"
BAD_JPEG = "bad_jpeg"
BAD_POSE = "bad_pose"
VIEW_MISMATCH = "view_mismatch"
UNKNOWN_RIG = "unknown_rig"
TOO_LARGE = "too_large"
UNSUPPORTED_VERSION = "unsupported_version"
UNAUTHORIZED = "unauthorized"
NOT_READY = "not_ready"
RENDER_FAILED = "render_failed"

# dropped reasons (Dropped.reason)
SUPERSEDED = "superseded"
"""A newer frame of the same session replaced this one before it was rendered."""
BUSY = "busy"
"""The engine's frame queue, shared by every session, was full."""
SLOW_CLIENT = "slow_client"
"""The relit frame was ready but the client had not read the ones before it."""
SCENE_CHANGED = "scene_changed"
"""The active scene changed while the frame waited."""


class ProtocolError(ValueError):
    """A message that does not follow the protocol.

    code : one of the error codes above; field : the offending field as a dotted path
    (``views[1].pose.quaternion``) or None; message : what was expected and what came.
    """

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        self.code = code
        self.message = message
        self.field = field
        super().__init__(f"{field}: {message}" if field else message)


# -- field readers -------------------------------------------------------------------------


def _type_name(value: object) -> str:
    return "null" if value is None else type(value).__name__


def _get(data: dict[str, Any], key: str, where: str, default: Any = ...) -> Any:
    if key not in data:
        if default is ...:
            raise ProtocolError(BAD_FIELD, "expected this field, got nothing", _join(where, key))
        return default
    return data[key]


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _int(value: Any, where: str, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ProtocolError(BAD_FIELD, f"expected an integer, got {_type_name(value)}", where)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ProtocolError(BAD_FIELD, f"expected an integer in [{lo}, {hi}], got {value}", where)
    return value


def _float(value: Any, where: str, lo: float | None = None, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError(BAD_FIELD, f"expected a number, got {_type_name(value)}", where)
    x = float(value)
    if not math.isfinite(x):
        raise ProtocolError(BAD_FIELD, f"expected a finite number, got {x}", where)
    if positive and x <= 0:
        raise ProtocolError(BAD_FIELD, f"expected a number > 0, got {x}", where)
    if lo is not None and x < lo:
        raise ProtocolError(BAD_FIELD, f"expected a number ≥ {lo}, got {x}", where)
    return x


def _str(value: Any, where: str, max_len: int = 64) -> str:
    if not isinstance(value, str):
        raise ProtocolError(BAD_FIELD, f"expected a string, got {_type_name(value)}", where)
    if not 1 <= len(value) <= max_len:
        raise ProtocolError(
            BAD_FIELD, f"expected 1 to {max_len} characters, got {len(value)}", where
        )
    return value


def _map(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ProtocolError(BAD_FIELD, f"expected a map, got {_type_name(value)}", where)
    return value


def _list(value: Any, where: str, lo: int, hi: int) -> list[Any]:
    if not isinstance(value, list | tuple):
        raise ProtocolError(BAD_FIELD, f"expected a list, got {_type_name(value)}", where)
    if not lo <= len(value) <= hi:
        raise ProtocolError(BAD_FIELD, f"expected {lo} to {hi} items, got {len(value)}", where)
    return list(value)


def _numbers(value: Any, n: int, where: str) -> tuple[float, ...]:
    items = _list(value, where, n, n)
    out = []
    for i, v in enumerate(items):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ProtocolError(
                BAD_POSE, f"expected {n} numbers, got {_type_name(v)} at [{i}]", where
            )
        out.append(float(v))
    return tuple(out)


# -- message parts -------------------------------------------------------------------------


@dataclass(frozen=True)
class ViewSpec:
    """One camera of an inline rig: its name and the intrinsics of its undistorted image
    (fx, fy, cx, cy in pixels, (0, 0) = centre of the top-left pixel; width, height px)."""

    name: str
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def to_wire(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "intrinsics": {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy},
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_wire(cls, data: Any, where: str) -> ViewSpec:
        d = _map(data, where)
        intr = _map(_get(d, "intrinsics", where), _join(where, "intrinsics"))
        iw = _join(where, "intrinsics")
        spec = cls(
            name=_str(_get(d, "name", where), _join(where, "name")),
            fx=_float(_get(intr, "fx", iw), _join(iw, "fx"), positive=True),
            fy=_float(_get(intr, "fy", iw), _join(iw, "fy"), positive=True),
            cx=_float(_get(intr, "cx", iw), _join(iw, "cx")),
            cy=_float(_get(intr, "cy", iw), _join(iw, "cy")),
            width=_int(_get(d, "width", where), _join(where, "width"), 1, 16384),
            height=_int(_get(d, "height", where), _join(where, "height"), 1, 16384),
        )
        return spec


@dataclass(frozen=True)
class Codec:
    """How the server encodes relit images: JPEG of `jpeg_quality` (1–100)."""

    jpeg_quality: int = 90

    def to_wire(self) -> dict[str, Any]:
        return {"format": "jpeg", "jpeg_quality": self.jpeg_quality}

    @classmethod
    def from_wire(cls, data: Any, where: str) -> Codec:
        d = _map(data, where)
        fmt = _get(d, "format", where, "jpeg")
        if fmt != "jpeg":
            raise ProtocolError(
                BAD_FIELD, f"expected format 'jpeg', got {fmt!r}", _join(where, "format")
            )
        q = _int(_get(d, "jpeg_quality", where, 90), _join(where, "jpeg_quality"), 1, 100)
        return cls(jpeg_quality=q)


@dataclass(frozen=True)
class FrameView:
    """One camera's captured image in a frame.

    name : the rig view it comes from. pose : camera-to-world (validated; small quaternion
    drift renormalised). jpeg : the undistorted image, JPEG. exposure : the camera's exposure
    relative to its calibration exposure (2.0 = twice as much light gathered), or None for
    the calibration exposure itself.
    """

    name: str
    pose: Pose
    jpeg: bytes
    exposure: float | None = None

    def to_wire(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "name": self.name,
            "pose": {
                "position": [float(x) for x in self.pose.position],
                "quaternion": [float(x) for x in self.pose.quaternion],
            },
            "jpeg": self.jpeg,
        }
        if self.exposure is not None:
            d["exposure"] = self.exposure
        return d

    @classmethod
    def from_wire(cls, data: Any, where: str) -> FrameView:
        d = _map(data, where)
        name = _str(_get(d, "name", where), _join(where, "name"))
        pw = _join(where, "pose")
        pose_d = _map(_get(d, "pose", where), pw)
        position = _numbers(_get(pose_d, "position", pw), 3, _join(pw, "position"))
        quaternion = _numbers(_get(pose_d, "quaternion", pw), 4, _join(pw, "quaternion"))
        try:
            pose = Pose.from_values(position, quaternion, pw)
        except InputError as exc:
            raise ProtocolError(BAD_POSE, exc.message, exc.where) from None
        jpeg = _get(d, "jpeg", where)
        if not isinstance(jpeg, bytes):
            raise ProtocolError(
                BAD_FIELD, f"expected JPEG bytes, got {_type_name(jpeg)}", _join(where, "jpeg")
            )
        if not jpeg.startswith(JPEG_MAGIC):
            raise ProtocolError(
                BAD_JPEG,
                f"expected JPEG data (starting ff d8 ff), got {jpeg[:3].hex(' ') or 'nothing'}",
                _join(where, "jpeg"),
            )
        exposure = _get(d, "exposure", where, None)
        if exposure is not None:
            exposure = _float(exposure, _join(where, "exposure"), positive=True)
        return cls(name, pose, jpeg, exposure)


@dataclass(frozen=True)
class RelitImage:
    """One relit view: its name and the JPEG (RGB)."""

    name: str
    jpeg: bytes

    def to_wire(self) -> dict[str, Any]:
        return {"name": self.name, "jpeg": self.jpeg}

    @classmethod
    def from_wire(cls, data: Any, where: str) -> RelitImage:
        d = _map(data, where)
        jpeg = _get(d, "jpeg", where)
        if not isinstance(jpeg, bytes):
            raise ProtocolError(
                BAD_FIELD, f"expected bytes, got {_type_name(jpeg)}", _join(where, "jpeg")
            )
        return cls(_str(_get(d, "name", where), _join(where, "name")), jpeg)


@dataclass(frozen=True)
class Timings:
    """Server-side durations of one frame, milliseconds: JPEG decode, wait in the engine
    queue, render, JPEG encode."""

    decode_ms: float = 0.0
    queue_ms: float = 0.0
    render_ms: float = 0.0
    encode_ms: float = 0.0

    def to_wire(self) -> dict[str, Any]:
        return {
            "decode_ms": self.decode_ms,
            "queue_ms": self.queue_ms,
            "render_ms": self.render_ms,
            "encode_ms": self.encode_ms,
        }

    @classmethod
    def from_wire(cls, data: Any, where: str) -> Timings:
        d = _map(data, where)
        vals = {
            k: _float(_get(d, k, where), _join(where, k), lo=0.0)
            for k in ("decode_ms", "queue_ms", "render_ms", "encode_ms")
        }
        return cls(**vals)


# -- messages ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """First message of a session.

    role : "hmd" or "observer" (an objective camera). protocol : PROTOCOL_VERSION the
    client speaks. rig : the name of a camera rig of the active scene, or None with `views`
    given inline. codec : how relit images come back. max_in_flight : frames the client
    allows in flight (accepted, not yet answered); the server may lower it. token : the
    viewer token, when the service has one and the client did not send it in the URL.
    """

    TYPE: ClassVar[str] = "hello"
    role: Role = "hmd"
    protocol: int = PROTOCOL_VERSION
    rig: str | None = None
    views: tuple[ViewSpec, ...] = ()
    codec: Codec = field(default_factory=Codec)
    max_in_flight: int = 2
    token: str | None = None

    def to_wire(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "type": self.TYPE,
            "role": self.role,
            "protocol": self.protocol,
            "codec": self.codec.to_wire(),
            "max_in_flight": self.max_in_flight,
        }
        if self.rig is not None:
            d["rig"] = self.rig
        if self.views:
            d["views"] = [v.to_wire() for v in self.views]
        if self.token is not None:
            d["token"] = self.token
        return d

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Hello:
        protocol = _int(_get(d, "protocol", ""), "protocol", 0)
        if protocol != PROTOCOL_VERSION:
            raise ProtocolError(
                UNSUPPORTED_VERSION,
                f"expected protocol {PROTOCOL_VERSION}, got {protocol}",
                "protocol",
            )
        role = _get(d, "role", "", "hmd")
        if role not in ROLES:
            raise ProtocolError(BAD_FIELD, f"expected one of {list(ROLES)}, got {role!r}", "role")
        rig = _get(d, "rig", "", None)
        if rig is not None:
            rig = _str(rig, "rig")
        raw_views = _get(d, "views", "", None)
        views: tuple[ViewSpec, ...] = ()
        if raw_views is not None:
            items = _list(raw_views, "views", 1, MAX_VIEWS)
            views = tuple(ViewSpec.from_wire(v, f"views[{i}]") for i, v in enumerate(items))
            names = [v.name for v in views]
            for i, n in enumerate(names):
                if n in names[:i]:
                    raise ProtocolError(BAD_FIELD, f"duplicate view name {n!r}", f"views[{i}].name")
        if (rig is None) == (not views):
            raise ProtocolError(
                BAD_FIELD,
                "expected exactly one of `rig` (a rig of the scene) or `views` (inline), got "
                + ("both" if rig is not None else "neither"),
                "rig",
            )
        codec = Codec.from_wire(_get(d, "codec", "", {}), "codec")
        mif = _int(_get(d, "max_in_flight", "", 2), "max_in_flight", 1, MAX_IN_FLIGHT)
        token = _get(d, "token", "", None)
        if token is not None:
            token = _str(token, "token", 512)
        return cls(role, protocol, rig, views, codec, mif, token)


@dataclass(frozen=True)
class Welcome:
    """The server's answer to hello.

    session_id : this session. scene_id : the active scene. state_version : the lighting
    state's version now. views : the session's cameras as resolved (a named rig expanded).
    max_in_flight : granted frames in flight. limits : the server's limits
    (``max_frame_bytes``, ``max_views``, ``max_bad_messages``, ``bad_window_s``).
    """

    TYPE: ClassVar[str] = "welcome"
    session_id: str
    scene_id: str
    state_version: int
    views: tuple[ViewSpec, ...]
    max_in_flight: int
    limits: dict[str, int | float] = field(default_factory=dict)
    protocol: int = PROTOCOL_VERSION

    def to_wire(self) -> dict[str, Any]:
        return {
            "type": self.TYPE,
            "protocol": self.protocol,
            "session_id": self.session_id,
            "scene_id": self.scene_id,
            "state_version": self.state_version,
            "views": [v.to_wire() for v in self.views],
            "max_in_flight": self.max_in_flight,
            "limits": dict(self.limits),
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Welcome:
        items = _list(_get(d, "views", ""), "views", 1, MAX_VIEWS)
        limits = _map(_get(d, "limits", "", {}), "limits")
        return cls(
            session_id=_str(_get(d, "session_id", ""), "session_id"),
            scene_id=_str(_get(d, "scene_id", ""), "scene_id"),
            state_version=_int(_get(d, "state_version", ""), "state_version", 0),
            views=tuple(ViewSpec.from_wire(v, f"views[{i}]") for i, v in enumerate(items)),
            max_in_flight=_int(_get(d, "max_in_flight", ""), "max_in_flight", 1, MAX_IN_FLIGHT),
            limits={str(k): v for k, v in limits.items()},
            protocol=_int(_get(d, "protocol", "", PROTOCOL_VERSION), "protocol", 0),
        )


@dataclass(frozen=True)
class Frame:
    """One capture of every view of the rig.

    seq : the client's sequence number (≥ 0; replies carry it back). capture_time : seconds
    on the client's monotonic clock when the images were captured. views : one per rig view,
    in any order, each named.
    """

    TYPE: ClassVar[str] = "frame"
    seq: int
    capture_time: float
    views: tuple[FrameView, ...]

    def to_wire(self) -> dict[str, Any]:
        return {
            "type": self.TYPE,
            "seq": self.seq,
            "capture_time": self.capture_time,
            "views": [v.to_wire() for v in self.views],
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Frame:
        seq = _int(_get(d, "seq", ""), "seq", 0, 2**63 - 1)
        capture_time = _float(_get(d, "capture_time", ""), "capture_time")
        items = _list(_get(d, "views", ""), "views", 1, MAX_VIEWS)
        views = tuple(FrameView.from_wire(v, f"views[{i}]") for i, v in enumerate(items))
        names = [v.name for v in views]
        for i, n in enumerate(names):
            if n in names[:i]:
                raise ProtocolError(VIEW_MISMATCH, f"duplicate view name {n!r}", f"views[{i}].name")
        return cls(seq, capture_time, views)


@dataclass(frozen=True)
class Relit:
    """The relit frame.

    seq, capture_time : as the frame sent them. state_version : the version of the
    lighting-state snapshot every view was rendered with. views : relit JPEGs in the order of
    the frame's views. timings : server durations in ms.
    """

    TYPE: ClassVar[str] = "relit"
    seq: int
    capture_time: float
    state_version: int
    views: tuple[RelitImage, ...]
    timings: Timings

    def to_wire(self) -> dict[str, Any]:
        return {
            "type": self.TYPE,
            "seq": self.seq,
            "capture_time": self.capture_time,
            "state_version": self.state_version,
            "views": [v.to_wire() for v in self.views],
            "timings": self.timings.to_wire(),
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Relit:
        items = _list(_get(d, "views", ""), "views", 1, MAX_VIEWS)
        return cls(
            seq=_int(_get(d, "seq", ""), "seq", 0),
            capture_time=_float(_get(d, "capture_time", ""), "capture_time"),
            state_version=_int(_get(d, "state_version", ""), "state_version", 0),
            views=tuple(RelitImage.from_wire(v, f"views[{i}]") for i, v in enumerate(items)),
            timings=Timings.from_wire(_get(d, "timings", ""), "timings"),
        )


@dataclass(frozen=True)
class Dropped:
    """A frame that will get no relit reply, and why (SUPERSEDED, BUSY, SLOW_CLIENT,
    SCENE_CHANGED)."""

    TYPE: ClassVar[str] = "dropped"
    seq: int
    reason: str

    def to_wire(self) -> dict[str, Any]:
        return {"type": self.TYPE, "seq": self.seq, "reason": self.reason}

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Dropped:
        return cls(_int(_get(d, "seq", ""), "seq", 0), _str(_get(d, "reason", ""), "reason"))


@dataclass(frozen=True)
class Error:
    """A refused message: `code` (see the module's codes), a message saying what was
    expected and what came, the offending `field` (dotted path) or None, and the frame's
    `seq` when it could be read."""

    TYPE: ClassVar[str] = "error"
    code: str
    message: str
    field: str | None = None
    seq: int | None = None

    def to_wire(self) -> dict[str, Any]:
        return {
            "type": self.TYPE,
            "code": self.code,
            "message": self.message,
            "field": self.field,
            "seq": self.seq,
        }

    @classmethod
    def from_wire(cls, d: dict[str, Any]) -> Error:
        f = _get(d, "field", "", None)
        seq = _get(d, "seq", "", None)
        return cls(
            _str(_get(d, "code", ""), "code"),
            _str(_get(d, "message", ""), "message", 4096),
            None if f is None else _str(f, "field", 256),
            None if seq is None else _int(seq, "seq", 0),
        )

    @classmethod
    def of(cls, exc: ProtocolError, seq: int | None = None) -> Error:
        return cls(exc.code, exc.message, exc.field, seq)


Message = Hello | Welcome | Frame | Relit | Dropped | Error
_TYPES: dict[str, Any] = {m.TYPE: m for m in (Hello, Welcome, Frame, Relit, Dropped, Error)}


def encode(message: Message) -> bytes:
    """One message as msgpack bytes (binary WebSocket payload)."""
    return msgpack.packb(message.to_wire(), use_bin_type=True)


def decode(data: bytes) -> Message:
    """Parse and validate one message; ProtocolError names the bad field."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(BAD_MESSAGE, f"expected a binary message, got {_type_name(data)}")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError) as exc:
        raise ProtocolError(
            BAD_MESSAGE, f"expected one msgpack map, got undecodable data ({exc})"
        ) from None
    if not isinstance(obj, dict):
        raise ProtocolError(BAD_MESSAGE, f"expected a msgpack map, got {_type_name(obj)}")
    kind = obj.get("type")
    cls = _TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(
            BAD_MESSAGE, f"expected type one of {sorted(_TYPES)}, got {kind!r}", "type"
        )
    msg: Message = cls.from_wire(obj)
    return msg


def peek_seq(data: bytes) -> int | None:
    """The `seq` of a message that failed validation, if it can be read at all (so that an
    error reply can name the frame)."""
    try:
        obj = msgpack.unpackb(bytes(data), raw=False)
    except Exception:
        return None
    seq = obj.get("seq") if isinstance(obj, dict) else None
    return seq if isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0 else None
