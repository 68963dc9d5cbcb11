"""`andon bench` end to end at a small size: the JSON a script reads, the table and the plot
for people. Speed itself is not asserted here (that is what the benchmark reports)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from andon.engine.bench import targets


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
    # the targets are stated at 640×480 per eye: a run at another size judges none
    assert result["targets"] == []


def _row(config: str, size: list[int], fps: float, over_null: float) -> dict[str, object]:
    return {
        "config": config,
        "resolution": size,
        "fps_median": fps,
        "relight_over_null": over_null,
    }


def test_targets_judge_the_default_rows_at_640x480_only() -> None:
    result = {
        "rows": [
            _row("default (lights still)", [640, 480], 62.5, 2.5),
            _row("default, every light moving", [640, 480], 29.4, 5.0),
            _row("default (lights still)", [1280, 1024], 11.0, 5.0),
            _row("default, every light moving", [1280, 1024], 100.0, 1.0),
            _row("shadows 512", [640, 480], 200.0, 1.0),
        ]
    }
    verdicts = {t["target"]: t for t in targets(result)}
    assert len(verdicts) == 3
    still = verdicts["lights still: at least 60 stereo fps"]
    assert still["met"] and abs(still["value"] - 62.5) < 1e-9 and still["bound"] == 60.0
    moving = verdicts["every light moving: at least 30 stereo fps"]
    assert not moving["met"] and abs(moving["value"] - 29.4) < 1e-9
    overhead = verdicts["lights still: relighting at most 2x the null pipeline"]
    assert not overhead["met"] and overhead["value"] == 2.5 and overhead["unit"] == "x null"
    assert all(t["resolution"] == [640, 480] for t in verdicts.values())
    # exactly at the bound counts as met; a run without the moving row judges only the rest
    result["rows"] = [_row("default (lights still)", [640, 480], 60.0, 2.0)]
    assert [t["met"] for t in targets(result)] == [True, True]


def test_rows_on_the_camera_path_see_every_pose_of_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from andon.engine.bench import FULL_ROWS, PATH_POSES, Bench
    from andon.engine.gl import GlEngine

    seen: list[tuple[float, ...]] = []
    relight = GlEngine.relight

    def spy(self: GlEngine, views: Any, state: Any) -> Any:
        seen.append(tuple(views[0].pose.position))
        return relight(self, views, state)

    monkeypatch.setattr(GlEngine, "relight", spy)
    rows = tuple(r for r in FULL_ROWS if r.path)
    assert [r.moving for r in rows] == [False, True]
    result = Bench(tmp_path, [(48, 36)], rows, frames=8, warmup=1).run()
    # the rig's poses a frame apart along the walk, each one used; the default it takes
    # turns with stands at the first
    assert len(set(seen)) == PATH_POSES
    for r in result["rows"]:
        assert r["camera_path"] is True
        assert r["over_default"] > 0.0
        # its error is that of the standing views' pose, which the reference is of
        assert 0.8 < r["within_1"] <= 1.0 and r["psnr_db"] > 20.0
    assert len(list(tmp_path.glob("capture_48x36*.npz"))) == PATH_POSES


def test_a_dragged_light_moves_alone() -> None:
    from andon.engine.bench import FULL_ROWS, moving_state
    from andon.engine.demo import demo_state

    base = demo_state(1.0)
    row, stepped = [r for r in FULL_ROWS if r.only]
    assert row.moving and row.only in {light.id for light in base.lights}
    assert stepped.only == row.only and (row.step, stepped.step) == (1, 3)
    for k in (1, 2):
        state = moving_state(base, k, row.only)
        for before, after in zip(base.lights, state.lights, strict=True):
            assert (after.position != before.position) == (after.id == row.only)
        assert state.version == base.version + k
    # every light moves without it
    assert all(
        a.position != b.position
        for a, b in zip(base.lights, moving_state(base, 1).lights, strict=True)
    )


def test_a_dimmed_light_changes_its_intensity_alone() -> None:
    from andon.engine.bench import FULL_ROWS, dimmed_state
    from andon.engine.demo import demo_state

    base = demo_state(1.0)
    (row,) = [r for r in FULL_ROWS if r.dimmed]
    assert not row.moving and row.dimmed in {light.id for light in base.lights}
    seen = set()
    for k in range(1, 30):
        state = dimmed_state(base, k, row.dimmed)
        for before, after in zip(base.lights, state.lights, strict=True):
            changed = after.model_dump(exclude={"intensity"}) != before.model_dump(
                exclude={"intensity"}
            )
            assert not changed  # position, colour and the rest stay
            if after.id == row.dimmed:
                f = after.intensity / before.intensity  # type: ignore[operator]
                assert 0.6 - 1e-12 <= f <= 0.9 + 1e-12
                seen.add(round(f, 6))
            else:
                assert after.intensity == before.intensity
        assert state.version == base.version + k
    assert len(seen) == 29  # a new value every frame


def test_a_light_dragged_in_steps_stands_between_them() -> None:
    from andon.engine.bench import FULL_ROWS, row_state
    from andon.engine.demo import demo_state

    (row,) = [r for r in FULL_ROWS if r.step > 1]
    base = demo_state(1.0)
    seen = [row_state(row, base, k) for k in range(9)]
    spots = [next(x for x in s.lights if x.id == row.only).position for s in seen]
    moved = [spots[k] != spots[k - 1] for k in range(1, 9)]
    assert moved == [False, False, True, False, False, True, False, False]  # every third
    assert spots[0] != base.light(row.only).position
    assert len({s.version for s in seen}) == 9  # every frame is a new state
