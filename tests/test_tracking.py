"""Pose sources: interpolation by time, static and replayed poses, the tracker calibration,
and the live Fastrak source on the simulator."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest

from andon.client.fastrak import FastrakConfig
from andon.client.fastrak_records import FastrakRecord, FastrakRecordError
from andon.client.fastrak_sim import FastrakSimulator
from andon.client.tracking import (
    DEFAULT_CAMERA,
    FastrakPoseSource,
    PoseTrack,
    ReplayPoseSource,
    StaticPoseSource,
    TrackerCalibration,
    TrackingError,
    interpolate_pose,
    load_samples,
)
from andon.engine.errors import InputError
from andon.engine.geometry import Pose, quaternion_from_axis_angle, quaternion_to_matrix

pytestmark = pytest.mark.timeout(10)


def _yaw(deg: float, position: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Pose:
    return Pose.from_values(position, quaternion_from_axis_angle([0, 0, 1], deg))


def _angle_deg(q0: np.ndarray, q1: np.ndarray) -> float:
    return math.degrees(2 * math.acos(min(1.0, abs(float(np.dot(q0, q1))))))


# -- interpolation --------------------------------------------------------------------------


def test_track_returns_samples_at_their_times_and_interpolates_between() -> None:
    tr = PoseTrack()
    tr.append(1.0, _yaw(0.0, (0.0, 0.0, 0.0)))
    tr.append(2.0, _yaw(90.0, (1.0, 2.0, -4.0)))
    tr.append(4.0, _yaw(90.0, (3.0, 2.0, -4.0)))
    assert tr.at(1.0) is tr.poses[0] and tr.at(2.0) is tr.poses[1] and tr.at(4.0) is tr.poses[2]
    mid = tr.at(1.5)
    assert mid.position == pytest.approx([0.5, 1.0, -2.0], abs=1e-12)
    assert mid.quaternion == pytest.approx(quaternion_from_axis_angle([0, 0, 1], 45.0), abs=1e-12)
    quarter = tr.at(1.25)
    assert _angle_deg(quarter.quaternion, tr.poses[0].quaternion) == pytest.approx(22.5, abs=1e-9)
    assert tr.at(3.0).position == pytest.approx([2.0, 2.0, -4.0], abs=1e-12)


def test_track_clamps_at_both_ends() -> None:
    tr = PoseTrack()
    tr.append(10.0, _yaw(10.0, (1.0, 0.0, 0.0)))
    tr.append(11.0, _yaw(20.0, (2.0, 0.0, 0.0)))
    assert tr.at(-1e9) is tr.poses[0]
    assert tr.at(9.999) is tr.poses[0]
    assert tr.at(11.001) is tr.poses[1]
    assert tr.span == (10.0, 11.0)


def test_track_rejects_time_going_back_and_replaces_equal_times() -> None:
    tr = PoseTrack()
    tr.append(1.0, _yaw(0.0))
    tr.append(1.0, _yaw(30.0))
    assert len(tr) == 1 and tr.at(1.0).quaternion == pytest.approx(_yaw(30.0).quaternion)
    with pytest.raises(InputError, match=r"expected a time after 1\.0, got 0\.5"):
        tr.append(0.5, _yaw(0.0))
    with pytest.raises(TrackingError, match="at least one pose sample"):
        PoseTrack().at(0.0)


def test_track_keeps_a_bounded_history() -> None:
    tr = PoseTrack(maxlen=10)
    for k in range(100):
        tr.append(float(k), _yaw(0.0, (float(k), 0.0, 0.0)))
    assert 10 <= len(tr) <= 20
    assert tr.at(98.5).position[0] == pytest.approx(98.5)


def test_slerp_takes_the_short_way_through_180() -> None:
    a, b = _yaw(170.0), _yaw(-170.0)  # 20° apart across ±180
    mid = interpolate_pose(a, b, 0.5)
    assert _angle_deg(mid.quaternion, _yaw(180.0).quaternion) == pytest.approx(0.0, abs=1e-6)


# -- static and replay ------------------------------------------------------------------------


def test_static_source() -> None:
    pose = _yaw(45.0, (1.0, 2.0, 3.0))
    src = StaticPoseSource(pose)
    assert src.pose_at(0.0) is pose and src.pose_at(1e6, "left") is pose
    stereo = StaticPoseSource({"left": pose, "right": _yaw(0.0)})
    assert stereo.pose_at(5.0, "left") is pose
    with pytest.raises(TrackingError, match="expected a camera in \\['left', 'right'\\], got 'x'"):
        stereo.pose_at(5.0, "x")


def _write_jsonl(path: Path, rows: list[object]) -> Path:
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return path


def test_replay_jsonl_interpolates_per_camera(tmp_path: Path) -> None:
    q0 = [1.0, 0.0, 0.0, 0.0]
    q90 = list(quaternion_from_axis_angle([0, 0, 1], 90.0))
    path = _write_jsonl(
        tmp_path / "poses.jsonl",
        [
            {"time": 0.0, "camera": "left", "position": [0, 0, 0], "quaternion": q0},
            {"time": 0.0, "camera": "right", "position": [0.06, 0, 0], "quaternion": q0},
            {"time": 2.0, "camera": "left", "position": [2, 0, 0], "quaternion": q90},
            {"time": 2.0, "camera": "right", "position": [2.06, 0, 0], "quaternion": q90},
        ],
    )
    src = ReplayPoseSource.from_file(path)
    assert sorted(src.cameras) == ["left", "right"]
    assert src.pose_at(1.0, "left").position == pytest.approx([1, 0, 0])
    assert src.pose_at(1.0, "right").position == pytest.approx([1.06, 0, 0])
    assert _angle_deg(src.pose_at(0.5, "left").quaternion, np.array(q0)) == pytest.approx(22.5)
    assert src.pose_at(-5.0, "left").position == pytest.approx([0, 0, 0])
    assert src.pose_at(50.0, "right").position == pytest.approx([2.06, 0, 0])
    src.align(100.0)
    assert src.pose_at(101.0, "left").position == pytest.approx([1, 0, 0])


def test_replay_reads_andon_tracker_output(tmp_path: Path) -> None:
    rec = {"station": 1, "status": " ", "position": [1.0, 2.0, 3.0], "units": "cm"}
    pose = {"position": [0.5, 0.0, 1.0], "quaternion": [1.0, 0.0, 0.0, 0.0]}
    path = _write_jsonl(
        tmp_path / "track.jsonl",
        [
            {**rec, "time": 10.0, "world_pose": {"left": pose}},
            {**rec, "time": 10.5, "world_pose": {"left": {**pose, "position": [1.5, 0, 1]}}},
        ],
    )
    src = ReplayPoseSource.from_file(path)
    assert src.cameras == ("left",)
    assert src.pose_at(10.25, "left").position == pytest.approx([1.0, 0.0, 1.0])


def test_replay_default_camera_answers_any_camera(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_text("time,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n1,1,0,0,1,0,0,0\n")
    src = ReplayPoseSource.from_file(path)
    assert src.cameras == (DEFAULT_CAMERA,)
    assert src.pose_at(0.5, "left").position == pytest.approx([0.5, 0, 0])


def test_replay_csv_with_cameras(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_text(
        "camera,time,x,y,z,qw,qx,qy,qz\n"
        "left,0,0,0,0,1,0,0,0\nright,0,1,0,0,1,0,0,0\n"
        "left,1,0,0,2,1,0,0,0\nright,1,1,0,2,1,0,0,0\n"
    )
    tracks = load_samples(path)
    assert tracks["right"].at(0.5).position == pytest.approx([1, 0, 1])


@pytest.mark.parametrize(
    ("name", "text", "where", "match"),
    [
        ("a.jsonl", '{"time": 0, "position": [0,0,0], "quaternion": [1,0,0,0]}\n{oops\n', 2,
         "invalid JSON"),
        ("a.jsonl", '\n\n[1, 2]\n', 3, "expected a JSON object, got list"),
        ("a.jsonl", '{"position": [0,0,0], "quaternion": [1,0,0,0]}\n', 1, "'time'"),
        ("a.jsonl", '{"time": 0, "position": [0,0,0], "quaternion": [2,0,0,0]}\n', 1,
         "unit quaternion"),
        ("a.jsonl", '{"time": 0, "position": [0,0], "quaternion": [1,0,0,0]}\n', 1,
         "expected 3 numbers"),
        ("a.jsonl", '{"time": 1, "position": [0,0,0], "quaternion": [1,0,0,0]}\n'
         '{"time": 1, "position": [0,0,0], "quaternion": [1,0,0,0]}\n', 2,
         "expected a time after 1.0, got 1"),
        ("a.jsonl", '{"time": "soon", "position": [0,0,0], "quaternion": [1,0,0,0]}\n', 1,
         "finite number of seconds"),
        ("a.jsonl", '{"time": 0, "station": 1, "position": [1,2,3], "euler": [0,0,0]}\n', 1,
         "world_pose"),
        ("b.csv", "time,x,y,z,qw,qx,qy\n", 1, "missing \\['qz'\\]"),
        ("b.csv", "time,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n1,0,zero,0,1,0,0,0\n", 3,
         "expected a number for y, got 'zero'"),
        ("b.csv", "time,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0\n", 2, "expected 8 fields, got 7"),
    ],
)  # fmt: skip
def test_bad_replay_files_name_the_line(
    tmp_path: Path, name: str, text: str, where: int, match: str
) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(InputError, match=match) as info:
        load_samples(path)
    assert info.value.where is not None and info.value.where.startswith(f"{path}:{where}")


def test_missing_and_empty_replay_files(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="readable file"):
        load_samples(tmp_path / "none.jsonl")
    (tmp_path / "empty.jsonl").write_text("\n")
    with pytest.raises(InputError, match="at least one pose sample"):
        load_samples(tmp_path / "empty.jsonl")


# -- calibration ------------------------------------------------------------------------------


def _hmd_calibration() -> TrackerCalibration:
    """Transmitter upright at (1, 2, 0.5); a camera 5 cm in front of the sensor (along its
    x), looking along sensor x, its image right along sensor y and image down along z."""
    tx_to_world = Pose.from_values([1.0, 2.0, 0.5], [0.0, 1.0, 0.0, 0.0])
    sensor_from_camera = np.eye(4)
    sensor_from_camera[:3, :3] = np.column_stack([[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    sensor_from_camera[:3, 3] = [0.05, 0.0, 0.0]
    sensor_to_camera = Pose.from_matrix(np.linalg.inv(sensor_from_camera))
    return TrackerCalibration(tx_to_world, {"left": sensor_to_camera}, station=1)


def test_world_pose_from_known_transforms() -> None:
    cal = _hmd_calibration()
    rec = FastrakRecord(1, " ", (30.48, -15.24, 0.0), (90.0, 0.0, 0.0), None, 0.0, "cm")
    sensor = cal.world_from_sensor(rec)
    assert sensor.position == pytest.approx([1.3048, 2.1524, 0.5], abs=1e-12)
    cam = cal.world_from_camera(rec, "left")
    # sensor x (az = 90 → transmitter +Y) is world −Y; the camera sits 5 cm along it
    assert cam.position == pytest.approx([1.3048, 2.1024, 0.5], abs=1e-12)
    r = cam.rotation
    assert r[:, 2] == pytest.approx([0, -1, 0], abs=1e-12)  # optical axis
    assert r[:, 1] == pytest.approx([0, 0, -1], abs=1e-12)  # image down = world down
    assert r[:, 0] == pytest.approx([-1, 0, 0], abs=1e-12)  # image right
    # the same pose from a quaternion record
    q = quaternion_from_axis_angle([0, 0, 1], 90.0)
    rec_q = FastrakRecord(1, " ", (12.0, -6.0, 0.0), None, tuple(q), 0.0, "in")
    cam_q = cal.world_from_camera(rec_q, "left")
    assert cam_q.position == pytest.approx(cam.position, abs=1e-12)
    assert quaternion_to_matrix(cam_q.quaternion) == pytest.approx(r, abs=1e-12)


def test_calibration_json_round_trip_and_errors(tmp_path: Path) -> None:
    cal = _hmd_calibration()
    path = tmp_path / "cal.json"
    cal.save(path)
    back = TrackerCalibration.load(path)
    assert back.station == 1 and back.cameras == ("left",)
    rec = FastrakRecord(1, " ", (1.0, 2.0, 3.0), (10.0, 20.0, 30.0), None, 0.0)
    assert back.world_from_camera(rec, "left").matrix() == pytest.approx(
        cal.world_from_camera(rec, "left").matrix(), abs=1e-12
    )
    with pytest.raises(InputError, match="expected a camera in \\['left'\\], got 'right'"):
        cal.world_from_camera(rec, "right")
    doc = json.loads(path.read_text())
    del doc["transmitter_to_world"]
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="'transmitter_to_world'"):
        TrackerCalibration.load(path)
    path.write_text("{not json")
    with pytest.raises(InputError, match="expected JSON"):
        TrackerCalibration.load(path)
    bad = cal.to_json()
    bad["sensor_to_camera"]["left"]["quaternion"] = [1.0, 1.0, 0.0, 0.0]
    with pytest.raises(InputError, match=r"sensor_to_camera\.left\.quaternion"):
        TrackerCalibration.from_json(bad)


def test_calibration_rejects_records_without_orientation() -> None:
    rec = FastrakRecord(1, " ", (1.0, 2.0, 3.0), None, None, 0.0)
    with pytest.raises(FastrakRecordError, match="Euler angles"):
        _hmd_calibration().world_poses(rec)


# -- the live source ------------------------------------------------------------------------


def test_fastrak_source_interpolates_records_and_reports_staleness() -> None:
    cal = _hmd_calibration()
    src = FastrakPoseSource(FastrakConfig("loop://", stations=(1, 2)), cal, stale_after_s=1.0)
    with pytest.raises(TrackingError, match="got none yet"):
        src.pose_at(0.0, "left")
    src.add_record(FastrakRecord(1, " ", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None, 10.0, "cm"))
    src.add_record(FastrakRecord(2, " ", (50.0, 0.0, 0.0), (0.0, 0.0, 0.0), None, 10.5, "cm"))
    src.add_record(FastrakRecord(1, " ", (10.0, 0.0, 0.0), (90.0, 0.0, 0.0), None, 11.0, "cm"))
    src.add_record(FastrakRecord(1, " ", (10.0, 0.0, 0.0), None, None, 11.5, "cm"))  # no angles
    assert src.rejected == 1
    a = cal.world_from_camera(
        FastrakRecord(1, " ", (5.0, 0.0, 0.0), (45.0, 0.0, 0.0), None, 0.0, "cm"), "left"
    )
    mid = src.pose_at(10.5, "left")
    # the position is lerped between the camera positions, not the sensor positions
    p0, p1 = src.pose_at(10.0, "left").position, src.pose_at(11.0, "left").position
    assert mid.position == pytest.approx((p0 + p1) / 2, abs=1e-12)
    assert mid.quaternion == pytest.approx(a.quaternion, abs=1e-12)
    assert src.pose_at(11.9, "left").position == pytest.approx(p1)
    with pytest.raises(TrackingError, match="within 1 s"):
        src.pose_at(12.5, "left")
    src.close()


def test_fastrak_source_on_the_simulator(tmp_path: Path) -> None:
    cal = _hmd_calibration()
    with FastrakSimulator(tmp_path / "tty", receivers=(1,)) as sim:
        cfg = FastrakConfig(sim.port, settle_s=0.01, command_pause_s=0.0, reply_timeout_s=1.0)
        with FastrakPoseSource(cfg, cal) as src:
            deadline = time.monotonic() + 3.0
            while True:
                try:
                    pose = src.pose_at(time.monotonic(), "left")
                    break
                except TrackingError:
                    assert time.monotonic() < deadline
                    time.sleep(0.01)
            assert np.all(np.isfinite(pose.position))
            assert np.linalg.norm(pose.quaternion) == pytest.approx(1.0)
        assert src.tracker.stats.records >= 1


def test_the_calibration_example_in_the_docs() -> None:
    doc = json.loads(
        """{
      "station": 1,
      "transmitter_to_world": {"position": [1.0, 2.0, 0.5], "quaternion": [0, 1, 0, 0]},
      "sensor_to_camera": {
        "left":  {"position": [0.0, 0.0, -0.05], "quaternion": [0.5, -0.5, -0.5, -0.5]},
        "right": {"position": [-0.064, 0.0, -0.05], "quaternion": [0.5, -0.5, -0.5, -0.5]}
      }
    }"""
    )
    assert doc == _docs_calibration()
    cal = TrackerCalibration.from_json(doc)
    rec = FastrakRecord(1, " ", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), None, 0.0, "cm")
    left, right = cal.world_from_camera(rec, "left"), cal.world_from_camera(rec, "right")
    # 5 cm in front of the sensor, looking along world +X, image down = world −Z
    assert left.position == pytest.approx([1.05, 2.0, 0.5], abs=1e-12)
    assert left.rotation[:, 2] == pytest.approx([1, 0, 0], abs=1e-12)
    assert left.rotation[:, 1] == pytest.approx([0, 0, -1], abs=1e-12)
    # the right camera is 6.4 cm to the image right: world −Y
    assert right.position - left.position == pytest.approx([0, -0.064, 0], abs=1e-12)


def _docs_calibration() -> object:
    text = (Path(__file__).resolve().parents[1] / "docs" / "tracker.md").read_text()
    start = text.index('```json\n{\n  "station"') + len("```json\n")
    return json.loads(text[start : text.index("```", start)])
