"""Camera pose sources: the Fastrak, a replayed file, a static pose; sampling by time.

Every source answers one question, "the world pose of camera `camera` at client time `t`"
(`PoseSource.pose_at`), with poses as in DESIGN.md §3: camera-to-world, world right-handed
Z up, metres, unit quaternion [w, x, y, z]. `t` is on the client's monotonic clock
(`time.monotonic()`, seconds), the clock of capture timestamps and of Fastrak records.

Between two samples around `t` the position is interpolated linearly and the rotation by
slerp; before the first sample the first is returned and after the last the last
(clamping, no extrapolation). A source that has poses only for the camera named
DEFAULT_CAMERA answers with them for every camera name (a mono rig or a single pose).

Tracker calibration: `TrackerCalibration` turns a Fastrak record into camera poses,
world_from_camera = transmitter_to_world ∘ transmitter_from_sensor(record) ∘
sensor_from_camera, see its docstring for the frames.
"""

from __future__ import annotations

import bisect
import csv
import json
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

from andon.client.fastrak import FastrakConfig, FastrakTracker, TrackerEvent
from andon.client.fastrak_records import FastrakError, FastrakRecord, sensor_pose
from andon.engine.errors import InputError
from andon.engine.geometry import Pose, slerp

DEFAULT_CAMERA = "default"


class TrackingError(Exception):
    """A pose that cannot be given: no sample yet, stale samples, unknown camera."""

    def __init__(
        self, message: str, *, camera: str | None = None, time: float | None = None
    ) -> None:
        self.message = message
        self.camera = camera
        self.time = time
        super().__init__(message)


# -- calibration ----------------------------------------------------------------------------


def _pose_json(pose: Pose) -> dict[str, list[float]]:
    return {
        "position": [float(v) for v in pose.position],
        "quaternion": [float(v) for v in pose.quaternion],
    }


def _pose_from_json(doc: Any, where: str) -> Pose:
    if not isinstance(doc, dict) or "position" not in doc or "quaternion" not in doc:
        raise InputError(
            f"expected an object with 'position' and 'quaternion', got {json.dumps(doc)[:80]}",
            where,
        )
    return Pose.from_values(doc["position"], doc["quaternion"], where)


@dataclass(frozen=True)
class TrackerCalibration:
    """The two calibrated transforms that turn a Fastrak record into camera poses.

    transmitter_to_world : the transmitter frame's pose in the world; maps transmitter
        coordinates to world coordinates, p_world = R·p_tx + t (metres). The transmitter
        frame is +X forward (away from the cable), +Y right, +Z **down** (sheet §5.1), so a
        transmitter lying upright with its +X along world +X has the quaternion
        [0, 1, 0, 0] (180° about X: tx +Y → world −Y, tx +Z → world −Z).
    sensor_to_camera : per camera name, the transform that maps **sensor-frame coordinates
        to that camera's frame** (OpenCV camera axes), p_cam = R·p_sensor + t: the sensor's
        pose expressed in the camera frame (its `position` is the sensor origin in camera
        coordinates, metres). This follows the same "X_to_Y maps X into Y" reading as
        transmitter_to_world and as a camera-to-world Pose. The conversion uses its inverse,
        sensor_from_camera. (A hand-eye "camera-to-sensor" result, e.g. OpenCV's
        R_cam2gripper/t_cam2gripper, is the inverse of this: invert it before storing.)
    station : the station whose receiver is rigidly mounted on the cameras.

    world_from_camera = transmitter_to_world · transmitter_from_sensor · sensor_from_camera.
    """

    transmitter_to_world: Pose
    sensor_to_camera: Mapping[str, Pose]
    station: int = 1

    def __post_init__(self) -> None:
        if not self.sensor_to_camera:
            raise InputError("expected at least one camera in sensor_to_camera, got none")
        if self.station not in (1, 2, 3, 4):
            raise InputError(f"expected station 1-4, got {self.station}", "station")
        object.__setattr__(self, "sensor_to_camera", dict(self.sensor_to_camera))

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.sensor_to_camera)

    def world_from_sensor(self, record: FastrakRecord) -> Pose:
        """The receiver's world pose (maps sensor coordinates to world coordinates)."""
        m = self.transmitter_to_world.matrix() @ sensor_pose(record).matrix()
        return Pose.from_matrix(m)

    def world_from_camera(self, record: FastrakRecord, camera: str) -> Pose:
        """The camera-to-world pose of `camera` (DESIGN.md §3) from one record.

        Raises FastrakRecordError for a record without position or orientation and
        InputError for an unknown camera."""
        if camera not in self.sensor_to_camera:
            raise InputError(
                f"expected a camera in {sorted(self.sensor_to_camera)}, got {camera!r}",
                "camera",
            )
        sensor_from_camera = self.sensor_to_camera[camera].inverse_matrix()
        m = self.transmitter_to_world.matrix() @ sensor_pose(record).matrix() @ sensor_from_camera
        return Pose.from_matrix(m)

    def world_poses(self, record: FastrakRecord) -> dict[str, Pose]:
        """{camera: camera-to-world pose} for every calibrated camera."""
        return {c: self.world_from_camera(record, c) for c in self.sensor_to_camera}

    def to_json(self) -> dict[str, Any]:
        return {
            "station": self.station,
            "transmitter_to_world": _pose_json(self.transmitter_to_world),
            "sensor_to_camera": {c: _pose_json(p) for c, p in self.sensor_to_camera.items()},
        }

    @classmethod
    def from_json(cls, doc: Any, where: str = "calibration") -> TrackerCalibration:
        """Parse `{"station": 1, "transmitter_to_world": {position, quaternion},
        "sensor_to_camera": {name: {position, quaternion}}}`. Raises InputError."""
        if not isinstance(doc, dict):
            raise InputError(f"expected a JSON object, got {type(doc).__name__}", where)
        unknown = set(doc) - {"station", "transmitter_to_world", "sensor_to_camera"}
        if unknown:
            raise InputError(f"expected no other keys, got {sorted(unknown)}", where)
        for key in ("transmitter_to_world", "sensor_to_camera"):
            if key not in doc:
                raise InputError(f"expected a '{key}' entry, got none", where)
        cams = doc["sensor_to_camera"]
        if not isinstance(cams, dict) or not cams:
            raise InputError("expected 'sensor_to_camera' to map camera names to poses", f"{where}")
        station = doc.get("station", 1)
        if not isinstance(station, int) or isinstance(station, bool):
            raise InputError(f"expected an integer station, got {station!r}", f"{where}.station")
        return cls(
            transmitter_to_world=_pose_from_json(
                doc["transmitter_to_world"], f"{where}.transmitter_to_world"
            ),
            sensor_to_camera={
                str(c): _pose_from_json(p, f"{where}.sensor_to_camera.{c}") for c, p in cams.items()
            },
            station=station,
        )

    @classmethod
    def load(cls, path: str | Path) -> TrackerCalibration:
        """Read a calibration JSON file (InputError naming the file on any problem)."""
        p = Path(path)
        try:
            doc = json.loads(p.read_text(encoding="utf-8"))
        except OSError as exc:
            raise InputError(f"expected a readable file, got {exc.strerror}", str(p)) from None
        except json.JSONDecodeError as exc:
            raise InputError(f"expected JSON, got {exc.msg}", f"{p}:{exc.lineno}") from None
        return cls.from_json(doc, str(p))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=2) + "\n", encoding="utf-8")


# -- interpolation --------------------------------------------------------------------------


def interpolate_pose(a: Pose, b: Pose, w: float) -> Pose:
    """Pose between `a` (w = 0) and `b` (w = 1): lerp of positions, slerp of rotations."""
    w = min(max(w, 0.0), 1.0)
    p = (1.0 - w) * a.position + w * b.position
    return Pose.from_values(p, slerp(a.quaternion, b.quaternion, w))


@dataclass
class PoseTrack:
    """Time-stamped poses of one camera, increasing in time, sampled with interpolation.

    maxlen : keep only the newest `maxlen` samples (live sources); None keeps all.
    """

    maxlen: int | None = None
    times: list[float] = field(default_factory=list)
    poses: list[Pose] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.times)

    def append(self, t: float, pose: Pose) -> None:
        """Add a sample. A time equal to the last one replaces that sample; an earlier time
        raises InputError."""
        if not math.isfinite(t):
            raise InputError(f"expected a finite time, got {t}")
        if self.times and t <= self.times[-1]:
            if t == self.times[-1]:
                self.poses[-1] = pose
                return
            raise InputError(f"expected a time after {self.times[-1]!r}, got {t!r}")
        self.times.append(t)
        self.poses.append(pose)
        if self.maxlen is not None and len(self.times) > 2 * self.maxlen:
            del self.times[: -self.maxlen]
            del self.poses[: -self.maxlen]

    @property
    def span(self) -> tuple[float, float]:
        """(first, last) sample time; raises TrackingError when empty."""
        if not self.times:
            raise TrackingError("expected at least one pose sample, got none")
        return self.times[0], self.times[-1]

    def at(self, t: float) -> Pose:
        """The pose at time `t`: interpolated between the samples around it, the first or
        last sample outside the span, the sample itself at a sample time."""
        if not self.times:
            raise TrackingError("expected at least one pose sample, got none", time=t)
        times = self.times
        if t <= times[0]:
            return self.poses[0]
        if t >= times[-1]:
            return self.poses[-1]
        i = bisect.bisect_right(times, t)
        t0, t1 = times[i - 1], times[i]
        if t == t0:
            return self.poses[i - 1]
        return interpolate_pose(self.poses[i - 1], self.poses[i], (t - t0) / (t1 - t0))


# -- sources --------------------------------------------------------------------------------


class PoseSource(Protocol):
    """What the streaming loop asks: the world pose of a camera at capture time t."""

    @property
    def cameras(self) -> tuple[str, ...]: ...

    def pose_at(self, t: float, camera: str = DEFAULT_CAMERA) -> Pose: ...

    def close(self) -> None: ...


def _camera_key(known: Mapping[str, Any], camera: str) -> str:
    if camera in known:
        return camera
    if len(known) == 1 and DEFAULT_CAMERA in known:
        return DEFAULT_CAMERA
    raise TrackingError(f"expected a camera in {sorted(known)}, got {camera!r}", camera=camera)


class StaticPoseSource:
    """The same pose(s) at every time: one Pose for all cameras, or one per camera."""

    def __init__(self, poses: Pose | Mapping[str, Pose]) -> None:
        self._poses = {DEFAULT_CAMERA: poses} if isinstance(poses, Pose) else dict(poses)
        if not self._poses:
            raise InputError("expected at least one pose, got none")

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self._poses)

    def pose_at(self, t: float, camera: str = DEFAULT_CAMERA) -> Pose:
        return self._poses[_camera_key(self._poses, camera)]

    def close(self) -> None:
        pass


class ReplayPoseSource:
    """Poses replayed from recorded samples, sampled by time with interpolation.

    tracks : {camera: PoseTrack}. time_offset : seconds added to file times to get client
        times (pose_at(t) looks up file time t − time_offset); `align(t0)` sets it so that
        the first sample plays at client time t0.
    """

    def __init__(self, tracks: Mapping[str, PoseTrack], time_offset: float = 0.0) -> None:
        self.tracks = {c: tr for c, tr in tracks.items() if len(tr)}
        if not self.tracks:
            raise InputError("expected at least one pose sample, got none")
        self.time_offset = time_offset

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.tracks)

    @property
    def start_time(self) -> float:
        """The earliest sample time in the file's clock."""
        return min(tr.span[0] for tr in self.tracks.values())

    def align(self, t0: float) -> None:
        """Play the first sample at client time `t0`."""
        self.time_offset = t0 - self.start_time

    def pose_at(self, t: float, camera: str = DEFAULT_CAMERA) -> Pose:
        return self.tracks[_camera_key(self.tracks, camera)].at(t - self.time_offset)

    def close(self) -> None:
        pass

    @classmethod
    def from_file(cls, path: str | Path) -> ReplayPoseSource:
        """Load a replay file: ``.csv`` or JSON lines (anything else). See `load_samples`."""
        return cls(load_samples(path))


CSV_COLUMNS = ("time", "x", "y", "z", "qw", "qx", "qy", "qz")


def load_samples(path: str | Path) -> dict[str, PoseTrack]:
    """Read pose samples, camera-to-world, metres, times in seconds, increasing per camera.

    JSON lines (one object a line, blank lines skipped), each either
      ``{"time": t, "position": [x, y, z], "quaternion": [w, x, y, z], "camera": "left"}``
      (camera optional: DEFAULT_CAMERA), or
      a line of ``andon tracker --json --calibration ...`` output: ``{"time": t,
      "station": n, ..., "world_pose": {camera: {"position", "quaternion"}}}``.
    CSV with a header naming at least ``time,x,y,z,qw,qx,qy,qz`` and optionally ``camera``.

    Raises InputError naming the file and line.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"expected a readable file, got {exc.strerror}", str(p)) from None
    except UnicodeDecodeError:
        raise InputError("expected a UTF-8 text file, got binary data", str(p)) from None
    tracks: dict[str, PoseTrack] = {}

    def add(camera: str, t: Any, pose: Pose, where: str) -> None:
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise InputError(f"expected a finite number of seconds for time, got {t!r}", where)
        track = tracks.setdefault(camera, PoseTrack())
        if track.times and float(t) <= track.times[-1]:
            raise InputError(
                f"camera {camera!r}: expected a time after {track.times[-1]!r}, got {t!r}", where
            )
        track.append(float(t), pose)

    if p.suffix.lower() == ".csv":
        _load_csv(text, str(p), add)
    else:
        _load_jsonl(text, str(p), add)
    if not tracks:
        raise InputError("expected at least one pose sample, got none", str(p))
    return tracks


def _load_jsonl(text: str, name: str, add: Callable[[str, Any, Pose, str], None]) -> None:
    for lineno, line in enumerate(text.splitlines(), 1):
        where = f"{name}:{lineno}"
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise InputError(
                f"expected a JSON object, got invalid JSON ({exc.msg})", where
            ) from None
        if not isinstance(obj, dict):
            raise InputError(f"expected a JSON object, got {type(obj).__name__}", where)
        if "time" not in obj:
            raise InputError("expected a 'time' entry, got none", where)
        if "world_pose" in obj:
            wp = obj["world_pose"]
            if not isinstance(wp, dict) or not wp:
                raise InputError("expected 'world_pose' to map camera names to poses", where)
            for cam, doc in wp.items():
                add(str(cam), obj["time"], _pose_from_json(doc, where), where)
        elif "station" in obj:
            raise InputError(
                "expected 'world_pose' in a tracker record (run andon tracker with "
                "--calibration), got a raw record in the transmitter frame",
                where,
            )
        else:
            cam = obj.get("camera", DEFAULT_CAMERA)
            if not isinstance(cam, str):
                raise InputError(f"expected a camera name, got {cam!r}", where)
            add(cam, obj["time"], _pose_from_json(obj, where), where)


def _load_csv(text: str, name: str, add: Callable[[str, Any, Pose, str], None]) -> None:
    rows = csv.reader(text.splitlines())
    header = next(rows, None)
    if header is None:
        raise InputError("expected a header line, got an empty file", f"{name}:1")
    header = [h.strip() for h in header]
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise InputError(f"expected columns {list(CSV_COLUMNS)}, missing {missing}", f"{name}:1")
    col = {h: i for i, h in enumerate(header)}
    for lineno, row in enumerate(rows, 2):
        where = f"{name}:{lineno}"
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise InputError(f"expected {len(header)} fields, got {len(row)}", where)
        try:
            vals = {c: float(row[col[c]]) for c in CSV_COLUMNS}
        except ValueError:
            bad = next(c for c in CSV_COLUMNS if not _is_float(row[col[c]]))
            raise InputError(f"expected a number for {bad}, got {row[col[bad]]!r}", where) from None
        pose = Pose.from_values(
            [vals["x"], vals["y"], vals["z"]],
            [vals["qw"], vals["qx"], vals["qy"], vals["qz"]],
            where,
        )
        cam = row[col["camera"]].strip() if "camera" in col else DEFAULT_CAMERA
        add(cam or DEFAULT_CAMERA, vals["time"], pose, where)


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class FastrakPoseSource:
    """Live camera poses from a FASTRAK through a TrackerCalibration.

    A context manager owning a FastrakTracker. Each record of `calibration.station`
    becomes one sample per camera at time received_time − latency_s (the unit's 4 ms
    latency plus transmission could be subtracted here; default 0). Records that cannot be
    converted (missing items) are counted in `rejected` and skipped; link problems are kept
    in `last_error`. `pose_at` raises TrackingError before the first sample and when the
    newest sample is older than `stale_after_s` at the time asked (a dead tracker is not
    silently frozen); otherwise it interpolates, clamping to the newest sample.

    `add_record` is the callback; it may be called directly (tests, recorded records).
    """

    def __init__(
        self,
        config: FastrakConfig,
        calibration: TrackerCalibration,
        *,
        history_s: float = 2.0,
        latency_s: float = 0.0,
        stale_after_s: float | None = 0.5,
    ) -> None:
        if calibration.station not in config.stations:
            raise InputError(
                f"expected the calibrated station {calibration.station} among the enabled "
                f"stations {list(config.stations)}",
                "station",
            )
        self.calibration = calibration
        self.latency_s = latency_s
        self.stale_after_s = stale_after_s
        maxlen = max(8, int(history_s * 120.0))
        self._tracks = {c: PoseTrack(maxlen) for c in calibration.cameras}
        self._lock = threading.Lock()
        self.rejected = 0
        self.last_error: FastrakError | None = None
        self.tracker = FastrakTracker(replace(config, queue_size=0), on_event=self._on_event)

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.calibration.cameras

    def __enter__(self) -> FastrakPoseSource:
        self.tracker.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def close(self) -> None:
        self.tracker.close()

    def _on_event(self, event: TrackerEvent) -> None:
        if isinstance(event, FastrakRecord):
            self.add_record(event)
        elif isinstance(event, FastrakError):
            self.last_error = event

    def add_record(self, record: FastrakRecord) -> None:
        """Turn one record into samples (ignores other stations)."""
        if record.station != self.calibration.station:
            return
        try:
            poses = self.calibration.world_poses(record)
        except (FastrakError, InputError) as exc:
            self.rejected += 1
            self.last_error = exc if isinstance(exc, FastrakError) else None
            return
        t = record.received_time - self.latency_s
        with self._lock:
            for cam, pose in poses.items():
                self._tracks[cam].append(t, pose)

    def pose_at(self, t: float, camera: str = DEFAULT_CAMERA) -> Pose:
        with self._lock:
            track = self._tracks[_camera_key(self._tracks, camera)]
            if not len(track):
                raise TrackingError(
                    "expected a tracker sample, got none yet", camera=camera, time=t
                )
            newest = track.times[-1]
            if self.stale_after_s is not None and t - newest > self.stale_after_s:
                raise TrackingError(
                    f"expected a tracker sample within {self.stale_after_s:g} s of t={t:.3f}, "
                    f"got the newest {t - newest:.3f} s older",
                    camera=camera,
                    time=t,
                )
            return track.at(t)


def pose_to_json(pose: Pose) -> dict[str, list[float]]:
    """{"position": [x, y, z], "quaternion": [w, x, y, z]} of a pose."""
    return _pose_json(pose)


__all__ = [
    "DEFAULT_CAMERA",
    "FastrakPoseSource",
    "PoseSource",
    "PoseTrack",
    "ReplayPoseSource",
    "StaticPoseSource",
    "TrackerCalibration",
    "TrackingError",
    "interpolate_pose",
    "load_samples",
    "pose_to_json",
]
