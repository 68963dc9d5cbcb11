"""`andon fit-material`, run as a subprocess on CSVs synthesised from real DoRF curves."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pydantic import TypeAdapter

from andon.engine.response import ResponseModel

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
DORF_B = DATA / "camera-response" / "dorf_B.txt"
GRID = np.arange(1024) / 1023
LEVELS = np.geomspace(5.0, 1400.0, 24)


def andon(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-W", "error", "-m", "andon", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@pytest.fixture(scope="module")
def measurements_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two materials: 'plaster' seen by a linear camera (DoRF 163), 'wood' by a gamma-0.4 one
    (DoRF 160); channel reflectances 0.8, 0.7, 0.5 of white; σ = 1 code noise; the top level
    saturates every channel of plaster."""
    curves = np.loadtxt(DORF_B)
    rng = np.random.default_rng(0)
    lux = np.repeat(LEVELS, 2)
    lines = ["material, lux, r, g, b"]
    for name, index in (("plaster", 163), ("wood", 160)):
        codes = []
        for rho in (0.8, 0.7, 0.5):
            i = rho * lux / 1000.0
            c = np.round(255 * np.interp(i, GRID, curves[index]) + rng.normal(0, 1, lux.shape))
            c = np.clip(c, 0, 255)
            c[i >= 1.0] = 255.0
            codes.append(c)
        lines += [
            f"{name}, {e:.4f}, {codes[0][j]:g}, {codes[1][j]:g}, {codes[2][j]:g}"
            for j, e in enumerate(lux)
        ]
    path = tmp_path_factory.mktemp("csv") / "measurements.csv"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_json_output(measurements_csv: Path) -> None:
    result = andon("fit-material", str(measurements_csv), "--json", cwd=measurements_csv.parent)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    doc = json.loads(result.stdout)
    assert list(doc) == ["materials"]
    assert list(doc["materials"]) == ["plaster", "wood"]
    adapter: TypeAdapter[ResponseModel] = TypeAdapter(ResponseModel)
    for name, kind in (("plaster", "linear"), ("wood", "power")):
        material = doc["materials"][name]
        assert list(material) == ["r", "g", "b"]
        for ch in "rgb":
            channel = material[ch]
            assert channel["kind"] == kind
            model = adapter.validate_python(channel["parameters"])
            assert model.kind == kind
            assert set(channel["candidates"]) == {"linear", "power", "table"}
            assert channel["heldout_rms"] == channel["candidates"][kind]
            assert 0.5 < channel["heldout_rms"] < 1.5
            assert channel["heldout_max"] >= channel["heldout_rms"]
            n = channel["n_samples"] + channel["excluded"]["saturated"]
            assert n + channel["excluded"]["black"] == 48
            assert channel["reason"].startswith(f"{kind}: held-out RMS")
    plaster_r = doc["materials"]["plaster"]["r"]
    assert plaster_r["excluded"]["saturated"] == 2  # the 1400 lux level, twice
    assert plaster_r["parameters"]["gain"] == pytest.approx(0.8 * 255 / 1000, rel=0.01)
    assert doc["materials"]["wood"]["g"]["parameters"]["exponent"] == pytest.approx(0.4, abs=0.02)


def test_table_output(measurements_csv: Path) -> None:
    result = andon("fit-material", str(measurements_csv), cwd=measurements_csv.parent)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].split()[:4] == ["material", "ch", "kind", "held-out"]
    rows = [line.split() for line in lines[1:7]]
    assert [(r[0], r[1], r[2]) for r in rows] == [
        ("plaster", "r", "linear"),
        ("plaster", "g", "linear"),
        ("plaster", "b", "linear"),
        ("wood", "r", "power"),
        ("wood", "g", "power"),
        ("wood", "b", "power"),
    ]
    assert any(line.startswith("wood g: power: held-out RMS") for line in lines)


def test_tolerance_flag_changes_the_choice(measurements_csv: Path) -> None:
    result = andon(
        "fit-material",
        str(measurements_csv),
        "--json",
        "--tolerance",
        "100",
        cwd=measurements_csv.parent,
    )
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    kinds = {m[ch]["kind"] for m in doc["materials"].values() for ch in "rgb"}
    assert kinds == {"linear"}  # within 100 code values the simplest kind always suffices
    assert "≤ tolerance 100.00" in doc["materials"]["wood"]["r"]["reason"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("material,lux,r,g,b\nwood,1,2,3,4\nwood,2,3,4\n", "line 3: expected 5 columns"),
        ("material,lux,r,g,b\nwood,1,2,3,4\n\nwood,2,3,x,5\n", "line 4: column 'g': expected a"),
        ("material,lux,r,g,b\nwood,nan,2,3,4\n", "line 2: column 'lux': expected a finite"),
        ("material,lux,r,g,b\nwood,-5,2,3,4\n", "line 2: column 'lux': expected an illuminance"),
        ("material,lux,r,g,b\nwood,5,2,300,4\n", "line 2: column 'g': expected a code value"),
        ("wood,1,2,3,4\n", "line 1: expected the header 'material,lux,r,g,b'"),
    ],
)
def test_malformed_csv_exits_2_with_line_number(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    result = andon("fit-material", str(path), "--json", cwd=tmp_path)
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.startswith(f"andon fit-material: error: {path}, {message}")


def test_unfittable_channel_exits_2_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "dark.csv"
    # the blue channel is black at every level
    path.write_text("material,lux,r,g,b\ntile,10,20,30,0\ntile,20,40,60,0\n", encoding="utf-8")
    result = andon("fit-material", str(path), cwd=tmp_path)
    assert result.returncode == 2
    assert "material 'tile' channel b: expected at least 2 distinct lux values" in result.stderr


def test_missing_file_and_bad_tolerance_exit_2(tmp_path: Path) -> None:
    result = andon("fit-material", str(tmp_path / "absent.csv"), cwd=tmp_path)
    assert result.returncode == 2
    assert "cannot read the file" in result.stderr
    result = andon("fit-material", "x.csv", "--tolerance", "-1", cwd=tmp_path)
    assert result.returncode == 2
    assert "--tolerance: expected a finite number ≥ 0, got '-1'" in result.stderr


def test_subcommand_imports_no_gl_web_or_mesh_modules(tmp_path: Path) -> None:
    code = (
        "import sys, andon.cli\n"
        "andon.cli._parser_for('fit-material')\n"
        "heavy = {'moderngl', 'fastapi', 'trimesh', 'cv2'} & set(sys.modules)\n"
        "print(sorted(heavy))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert result.stdout.strip() == "[]"
