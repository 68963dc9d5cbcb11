"""`andon bench` end to end at a small size: the JSON a script reads, the table and the plot
for people. Speed itself is not asserted here (that is what the benchmark reports)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def test_bench_quick_writes_json_table_and_plot(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    proc = subprocess.run(
        [sys.executable, "-m", "andon", "bench", "--quick", "--json", "--out", str(out)]
        + ["--resolutions", "96x72", "--frames", "3"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert {"renderer", "cpu", "gpu"} <= set(result["machine"])
    calibration = result["machine"]["calibration"]
    assert calibration["python_loop_ms"] > 0.0 and calibration["numpy_float32_ms"] > 0.0
    rows = result["rows"]
    assert [r["config"] for r in rows][:2] == [
        "default (lights still)",
        "default, every light moving",
    ]
    for r in rows:
        assert r["resolution"] == [96, 72]
        assert 0.0 < r["ms_median"] <= r["ms_p95"]
        # two timing passes at different times of the run; the lower median is reported
        assert len(r["passes"]) == 2
        assert r["ms_median"] == min(p["ms_median"] for p in r["passes"])
        assert 0.0 <= r["within_1"] <= 1.0 and r["psnr_db"] > 20.0
        # a setting's second pass alternates with the default's: its ratio to the default
        if r["config"].startswith("default"):
            assert r["over_default"] is None
        else:
            assert r["over_default"] > 0.0
    # the still default is served from the illuminance map, the moving one per pixel: the
    # map's texels show in the error, but both stay close to the reference
    assert all(r["within_1"] > 0.8 for r in rows)
    (base,) = result["baselines"]
    assert base["resolution"] == [96, 72]
    assert base["null_ms_median"] > 0.0 and base["numpy_ms_median"] > base["null_ms_median"]
    assert json.loads((out / "bench.json").read_text())["rows"] == rows
    table = (out / "bench.md").read_text()
    assert "| default (lights still) | 96×72 |" in table and "null pipeline" in table
    assert "| × default |" in table
    assert "calibration: Python loop" in table
    assert (out / "bench.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
