"""Photometric read-outs (float64 reference on the engine thread): the probe's split by
light against closed forms and the relit pixel, the false-colour map and its scale."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_server_harness import STATE, tiny_scene

from andon.engine.bundle import load_bundle
from andon.engine.geometry import Intrinsics, look_at
from andon.engine.lighting import parse_lighting_state
from andon.engine.reference import ReferenceRelighter, View
from andon.engine.renderer import ReferenceRenderer
from andon.server.readouts import (
    Camera,
    ObserverCamera,
    default_observer,
    false_colour,
    observer_capture,
    probe,
    scale_bar,
)
from andon.server.worker import EngineScene


@pytest.fixture
def tiny(make_bundle: Callable[..., Path]) -> Path:
    return tiny_scene(make_bundle)


INTR = Intrinsics(40.0, 40.0, 24.0, 18.0, 49, 37)  # pixel (24, 18) is the optical axis
TARGET = (0.6, -0.6, 0.0)  # on the floor, straight below the light "key" (0.8 m up)


@pytest.fixture
def engine(tiny: Path) -> EngineScene:
    bundle = load_bundle(tiny)
    return EngineScene("bundle", bundle, ReferenceRenderer(bundle), 1)


def test_probe_splits_the_illuminance_by_light(engine: EngineScene) -> None:
    state = parse_lighting_state(STATE, "state")
    pose = look_at((0.6, -2.0, 1.5), TARGET)
    captured = np.full((37, 49, 3), 60, np.uint8)
    got = probe(engine, Camera(INTR, pose, captured), state, 24, 18)
    assert got["layer"] == "surface" and got["material"] == "m"
    assert np.allclose(got["point"], TARGET, atol=1e-9)
    key = {x["id"]: x for x in got["lights"]}["key"]
    assert key["lux"] == pytest.approx(40.0 / 0.8**2, rel=1e-9)  # I·cos0/d², white light
    assert got["real"]["rgb"] == pytest.approx([25.0, 25.0, 25.0])  # tone 0.5 · (60 − 10)
    assert got["total"]["lux"] == pytest.approx(62.5 + 25.0)
    # the read-out is what the relit pixel shows: c' = 10 + total
    relit = ReferenceRelighter(engine.bundle).relight_view(View(captured, INTR, pose), state)
    assert relit.codes[18, 24] == pytest.approx([97.5] * 3)


def test_exposure_scales_the_real_part_only(engine: EngineScene) -> None:
    state = parse_lighting_state(STATE, "state")
    pose = look_at((0.6, -2.0, 1.5), TARGET)
    captured = np.full((37, 49, 3), 60, np.uint8)
    got = probe(engine, Camera(INTR, pose, captured, exposure=2.0), state, 24, 18)
    assert got["real"]["lux"] == pytest.approx(12.5)
    assert {x["id"]: x for x in got["lights"]}["key"]["lux"] == pytest.approx(62.5)


def test_probe_outside_the_image_is_refused(engine: EngineScene) -> None:
    state = parse_lighting_state(STATE, "state")
    with pytest.raises(ValueError, match="inside 49x37"):
        probe(engine, Camera(INTR, look_at((0, -2, 1), (0, 0, 0))), state, 49, 0)


def test_false_colour_map_and_scale(engine: EngineScene) -> None:
    state = parse_lighting_state(STATE, "state")
    obs = default_observer(engine, 64)
    intr, pose = obs.camera()
    cam = Camera(intr, pose, observer_capture(engine, intr, pose))
    image, lo, hi = false_colour(engine, cam, state)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8
    assert lo < hi and np.log10(lo) % 1 == 0 and np.log10(hi) % 1 == 0  # whole decades
    _, lo2, hi2 = false_colour(engine, cam, state, 5.0, 500.0)
    assert (lo2, hi2) == (5.0, 500.0)
    ticks = scale_bar(1.0, 1000.0, 4)
    assert [t["lux"] for t in ticks] == pytest.approx([1.0, 10.0, 100.0, 1000.0])
    assert isinstance(obs, ObserverCamera) and obs.to_json()["width"] == 64
