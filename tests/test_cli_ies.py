"""`andon ies FILE [--json]` run as a user runs it: a subprocess on the real files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from andon.engine.ies import load_ies

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "ies"


def _andon(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "andon", *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    ("name", "version", "kind", "nv", "nh", "symmetry", "lamp_lumens"),
    [
        ("echowuzangye_1.IES", "LM-63-2002", "C", 74, 12, "quadrant", None),
        ("echowuzangye_flood_2.2.ies", "LM-63-2002", "B", 45, 45, "none", None),
        ("renderpipeline_overhead.ies", "LM-63-1995", "C", 19, 5, "quadrant", 40000.0),
        ("renderpipeline_vee.ies", "LM-63-1986", "C", 19, 1, "axial", 2350.0),
        ("photon-v2_9.IES", "LM-63-1991", "C", 29, 1, "axial", 5000.0),
        ("photompy_tilt_include_v19.ies", "LM-63-2019", "C", 5, 3, "quadrant", None),
    ],
)
def test_json_summary_of_real_files(
    name: str,
    version: str,
    kind: str,
    nv: int,
    nh: int,
    symmetry: str,
    lamp_lumens: float | None,
) -> None:
    path = DATA / name
    proc = _andon("ies", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["file"] == str(path)
    assert out["version"] == version
    assert out["photometric_type"] == kind
    assert (out["vertical_angles"], out["horizontal_angles"]) == (nv, nh)
    assert out["candela_shape"] == [nh, nv]
    assert out["symmetry"] == symmetry
    assert out["lamp_lumens"] == lamp_lumens
    phot = load_ies(path)
    assert out["max_candela"] == pytest.approx(phot.max_candela, rel=1e-12)
    assert out["total_lumens"] == pytest.approx(phot.total_lumens, rel=1e-12)
    if lamp_lumens is None:
        assert out["luminaire_efficiency"] is None and out["absolute"] is True
    else:
        assert out["luminaire_efficiency"] == pytest.approx(out["total_lumens"] / lamp_lumens)
    assert out["units"] in ("feet", "metres")
    assert out["keywords"] == dict(phot.keywords)


def test_json_carries_the_multiplier_and_keywords() -> None:
    out = json.loads(_andon("ies", str(DATA / "echowuzangye_1.IES"), "--json").stdout)
    assert out["candela_multiplier"] == pytest.approx(1.032007)
    assert out["total_lumens"] == pytest.approx(9217.0, rel=3e-3)  # [_ABSOLUTELUMENS] 9217
    assert out["keywords"]["MANUFAC"] == "RAB LIGHTING INC."
    assert out["units"] == "feet"
    assert out["tilt"] == "NONE"
    tilt = json.loads(_andon("ies", str(DATA / "photompy_tilt_include_v19.ies"), "--json").stdout)
    assert (tilt["tilt"], tilt["tilt_geometry"], tilt["tilt_angles"]) == ("INCLUDE", 1, 7)
    assert tilt["file_generation_type"] == "1.10000"


def test_text_summary() -> None:
    proc = _andon("ies", str(DATA / "renderpipeline_vee.ies"))
    assert proc.returncode == 0, proc.stderr
    assert "LM-63-1986, type C, symmetry axial" in proc.stdout
    assert "19 vertical (0 to 90 deg), 1 horizontal" in proc.stdout
    assert "relative to 1 x 2350 lm" in proc.stdout and "luminaire efficiency" in proc.stdout


def test_malformed_file_exits_2_with_the_message(tmp_path: Path) -> None:
    data = (DATA / "echowuzangye_5.IES").read_bytes()
    bad = tmp_path / "broken.ies"
    bad.write_bytes(data.replace(b"278 278 277 275", b"278 278 2x7 275", 1))
    proc = _andon("ies", str(bad), "--json")
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.startswith(f"andon ies: error: {bad} line 37: expected a number")
    assert "'2x7'" in proc.stderr


def test_missing_file_exits_2(tmp_path: Path) -> None:
    proc = _andon("ies", str(tmp_path / "absent.ies"))
    assert proc.returncode == 2
    assert "absent.ies: file not found" in proc.stderr


def test_ies_command_imports_no_gl_web_mesh_or_opencv_module() -> None:
    code = (
        "import sys\n"
        "from andon.cli import main\n"
        f"rc = main(['ies', {str(DATA / 'echowuzangye_3.IES')!r}, '--json'])\n"
        "heavy = [m for m in ('moderngl', 'fastapi', 'trimesh', 'cv2') if m in sys.modules]\n"
        "print('RESULT', rc, heavy, file=sys.stderr)\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert "RESULT 0 []" in proc.stderr, proc.stderr
    assert json.loads(proc.stdout)["symmetry"] == "none"
