"""`andon tracker` run as a user runs it: a subprocess reading the simulator on a pty."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from andon.client.fastrak_records import FastrakRecord
from andon.client.fastrak_sim import FastrakSimulator, SimState
from andon.client.tracking import TrackerCalibration
from andon.engine.geometry import Pose

pytestmark = pytest.mark.timeout(20)

ROOT = Path(__file__).resolve().parents[1]
FAST = ["--command-pause", "0"]


def _andon(*args: str, timeout: float = 15) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "andon", "tracker", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[FastrakSimulator]:
    with FastrakSimulator(tmp_path / "ttyFASTRAK", receivers=(1, 2)) as s:
        yield s


def _lines(proc: subprocess.CompletedProcess[str]) -> list[dict[str, object]]:
    assert proc.returncode == 0, proc.stderr
    return [json.loads(line) for line in proc.stdout.splitlines()]


def test_json_records_in_centimetres(sim: FastrakSimulator) -> None:
    out = _lines(_andon("--port", sim.port, "--json", "--count", "5", *FAST))
    assert len(out) == 5
    sent = {s.data.decode(): s for s in sim.sent_records()}
    for obj in out:
        assert set(obj) == {"station", "status", "position", "euler", "units", "time"}
        assert (obj["station"], obj["status"], obj["units"]) == (1, " ", "cm")
        assert isinstance(obj["time"], float)
    # the values are those the simulator sent (ASCII: 2 decimals)
    by_pos = {tuple(round(v, 2) for v in s.position): s for s in sent.values()}
    for obj in out:
        pos = obj["position"]
        assert isinstance(pos, list)
        s = by_pos[tuple(pos)]
        assert obj["euler"] == pytest.approx(list(s.euler), abs=0.005 + 1e-9)
    log = sim.command_log()
    assert log[:4] == [b"c", b"F", b"S", b"u"] and b"O1,2,4,1" in log


def test_binary_quaternion_two_stations(sim: FastrakSimulator) -> None:
    out = _lines(
        _andon(
            "--port", sim.port, "--json", "--count", "6", "--stations", "1,2",
            "--format", "binary", "--quaternion", "--units", "in", *FAST,
        )
    )  # fmt: skip
    assert [o["station"] for o in out] in ([1, 2] * 3, [2, 1] * 3)
    for o in out:
        assert "euler" not in o and o["units"] == "in"
        q = np.array(o["quaternion"])
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-6)
    assert b"f" in sim.command_log() and b"O2,2,11,1" in sim.command_log()


def test_no_init_listens_only(tmp_path: Path) -> None:
    state = SimState(continuous=True, binary=True)
    state.items[1] = (2, 4, 11, 1)
    with FastrakSimulator(tmp_path / "tty", state=state) as s:
        out = _lines(
            _andon(
                "--port", s.port, "--json", "--count", "3", "--no-init",
                "--format", "binary", "--items", "2,4,11,1",
            )
        )  # fmt: skip
        assert s.command_log() == []
    assert all(o["units"] == "in" and "euler" in o and "quaternion" in o for o in out)


def test_world_pose_with_a_calibration(sim: FastrakSimulator, tmp_path: Path) -> None:
    cal = TrackerCalibration(
        Pose.from_values([0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 0.0]),
        {
            "left": Pose.from_values([0.03, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
            "right": Pose.from_values([-0.03, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]),
        },
    )
    path = tmp_path / "cal.json"
    cal.save(path)
    out = _lines(
        _andon("--port", sim.port, "--json", "--count", "2", "--calibration", str(path), *FAST)
    )
    for o in out:
        wp = o["world_pose"]
        assert isinstance(wp, dict) and set(wp) == {"left", "right"}
        rec = FastrakRecord(1, " ", tuple(o["position"]), tuple(o["euler"]), None, 0.0, "cm")  # type: ignore[arg-type]
        for cam in ("left", "right"):
            expected = cal.world_from_camera(rec, cam)
            assert wp[cam]["position"] == pytest.approx(list(expected.position), abs=1e-12)
            assert wp[cam]["quaternion"] == pytest.approx(list(expected.quaternion), abs=1e-12)
        # the two cameras are 6 cm apart
        d = np.subtract(wp["left"]["position"], wp["right"]["position"])
        assert np.linalg.norm(d) == pytest.approx(0.06, abs=1e-12)


def test_polled_mode_and_text_output(sim: FastrakSimulator) -> None:
    proc = _andon("--port", sim.port, "--count", "3", "--mode", "polled", *FAST)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 3
    assert all(line.startswith("station 1  ok  pos cm ") and "az/el/roll" in line for line in lines)
    assert sim.command_log().count(b"P") == 3
    assert b"C" not in sim.command_log()


def test_reconnect_is_reported_on_stderr(tmp_path: Path) -> None:
    """Unplug while the command runs: it reports the loss, reconnects and goes on."""
    with FastrakSimulator(tmp_path / "tty") as s:
        proc = subprocess.Popen(
            [sys.executable, "-m", "andon", "tracker", "--port", s.port, "--json",
             "--count", "40", *FAST],
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        try:
            assert proc.stdout is not None
            first = proc.stdout.readline()
            assert json.loads(first)["station"] == 1
            s.unplug()
            s.replug()
            out, err = proc.communicate(timeout=15)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, err
    assert len(out.splitlines()) == 39
    assert "expected the port" in err and "reconnected" in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--items", "2,16,1"], "expected output items from"),
        (["--items", "2,4,1", "--quaternion"], "either --items or --quaternion"),
        (["--no-init", "--mode", "polled"], "cannot go with --no-init"),
        (["--stations", "1,5"], "expected stations between 1 and 4"),
        (["--count", "0"], "--count of at least 1"),
    ],
)
def test_bad_arguments_exit_2(sim: FastrakSimulator, args: list[str], message: str) -> None:
    proc = _andon("--port", sim.port, *args)
    assert proc.returncode == 2
    assert message in proc.stderr and proc.stdout == ""


def test_unopenable_port_and_silent_tracker_exit_2(tmp_path: Path) -> None:
    proc = _andon("--port", str(tmp_path / "nothing"))
    assert proc.returncode == 2 and "could not open" in proc.stderr
    master, slave = os.openpty()
    try:
        proc = _andon(
            "--port", os.ttyname(slave), "--reset-wait", "0", "--reply-timeout", "0.3", *FAST
        )
    finally:
        os.close(master)
        os.close(slave)
    assert proc.returncode == 2
    assert "could not initialise" in proc.stderr and "status record" in proc.stderr


def test_tracker_command_stays_light(sim: FastrakSimulator) -> None:
    probe = (
        "import json, sys\n"
        "from andon.cli import main\n"
        "code = main(sys.argv[1:])\n"
        "heavy = ['moderngl', 'fastapi', 'uvicorn', 'trimesh', 'cv2', 'scipy']\n"
        "print(json.dumps({'code': code, 'loaded': [m for m in heavy if m in sys.modules]}))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe, "tracker", "--port", sim.port, "--count", "1", *FAST],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=15,
    )
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last == {"code": 0, "loaded": []}, proc.stderr
