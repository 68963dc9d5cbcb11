"""A settled frame depends on the lighting state and the views, not on the edits that led
there. The engine keeps a great deal between frames — shadow tiles in their places, lights'
illuminance maps at unit gain, sums with differences added, parked maps of lights switched
off, the lightmaps in the sum, lights on the moving path until they stop — so random walks
of what operators do (move, aim and dim lights, change colours, switch them, their shadows
on and off, add and remove lights of every kind, emitters' transparency and shell meshes,
glare, the baked lights' dimmers and keyframe time, tone, spot cones) and of the views (the
camera moving, one eye or two, another frame size) run through one engine, and at
intervals its settled frame is compared with that of a fresh engine settled on the same
state: off by more than one code value only on the reference's edges (a shadow tile's
texels depend on where in the atlas it lies), never in the interior. Every frame on the way
must render."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from andon.engine.agreement import compare
from andon.engine.bundle import load_bundle
from andon.engine.demo import build_demo, demo_state, path_pose, view_poses
from andon.engine.gl import GlContext, GlEngine, GpuSettings
from andon.engine.gl.settle import SETTLE_MAX
from andon.engine.lighting import (
    BakedLightState,
    Emitter,
    Glare,
    LightingState,
    PointLight,
    SpotLight,
)
from andon.engine.reference import ReferenceRelighter, View

# where added and moved lights may stand in the demo's room (metres)
ROOM_LO, ROOM_HI = np.array([0.2, 0.2, 0.3]), np.array([3.8, 2.8, 2.4])
EDITS = (
    "move",
    "dim",
    "colour",
    "switch",
    "shadows",
    "add",
    "remove",
    "transparency",
    "shell",
    "cone",
    "aim",
    "radius",
    "photometry",
    "kind",
    "glare",
    "baked",
    "time",
    "tone",
    "camera",
)
MAX_LIGHTS = 7
# enough for every light to count as stopped (an edit that follows another within
# SETTLE_MAX frames waits up to SETTLE_MAX), then get its full-resolution tiles and enter
# the maps, one light a frame each
SETTLE_FRAMES = SETTLE_MAX + 2 * MAX_LIGHTS + 2


@pytest.fixture(scope="module")
def gl() -> Iterator[GlContext]:
    with GlContext() as context:
        yield context


@pytest.fixture(scope="module")
def demo(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[Any, ReferenceRelighter, dict[str, list[View]]]:
    """The demo (lightmaps at 96²), its reference, and the views a walk moves between:
    both eyes at two poses of its path at a quarter of the rig's resolution, one eye alone,
    and both eyes at a third pose at 0.3 of it (another frame size)."""
    bundle = load_bundle(
        build_demo(tmp_path_factory.mktemp("demo") / "demo", lightmap_resolution=96)
    )
    ref = ReferenceRelighter(bundle)
    rig = bundle.scene.rig("hmd")
    views: dict[str, list[View]] = {}
    for name, t, scale in (("stereo", 1.0, 0.25), ("moved", 1.5, 0.25), ("larger", 2.0, 0.3)):
        size = rig.views[0].intrinsics.to_intrinsics().scaled(scale)
        poses = view_poses(rig, path_pose(bundle.scene.camera_paths[0], t))
        views[name] = [View(ref.capture(size, p), size, p) for p in poses]
    views["mono"] = views["stereo"][:1]
    return bundle, ref, views


def _new_light(rng: np.random.Generator, light_id: str) -> Any:
    common: dict[str, Any] = {
        "id": light_id,
        "position": tuple(float(x) for x in rng.uniform([0.5, 0.5, 0.6], [3.5, 2.5, 2.3])),
        "shadows": bool(rng.integers(2)),
        "color": tuple(float(x) for x in rng.uniform(0.5, 1.0, 3)),
    }
    photometry = int(rng.integers(3))  # none, the file's candela, the file scaled
    if photometry:
        common["ies"] = "downlight.ies"
    if photometry != 1:
        common["intensity"] = float(rng.uniform(20.0, 400.0))
    kind = int(rng.integers(3))
    if kind == 0:
        return PointLight(**common)
    if kind == 1:
        d = rng.normal(0.0, 1.0, 3)
        d[2] = -abs(d[2]) - 0.5
        d /= np.linalg.norm(d)
        return SpotLight(
            **common,
            direction=tuple(float(x) for x in d),
            outer_angle=float(rng.uniform(15.0, 60.0)),
            inner_angle=5.0,
        )
    if "intensity" not in common:
        common["intensity"] = 10.0
    return Emitter(
        **common,
        transparency=float(rng.uniform(0.0, 1.0)),
        shell_radius=float(rng.uniform(0.02, 0.1)),
    )


def _edit(rng: np.random.Generator, state: LightingState, name: str) -> LightingState:
    """`state` after the edit `name` (EDITS) of random extent; "camera" leaves it as is."""
    lights = list(state.lights)
    update: dict[str, Any] = {}
    i = int(rng.integers(len(lights))) if lights else -1
    light = lights[i] if lights else None
    if name == "add" or (light is None and name not in ("glare", "baked", "time", "tone")):
        if len(lights) < MAX_LIGHTS:
            lights.append(_new_light(rng, f"added-{rng.integers(1 << 30)}"))
    elif name == "remove":
        lights.pop(i)
    elif name == "move":
        p = np.clip(np.asarray(light.position) + rng.normal(0.0, 0.15, 3), ROOM_LO, ROOM_HI)
        lights[i] = light.model_copy(update={"position": tuple(float(x) for x in p)})
    elif name == "dim":
        factor = float(rng.choice([0.0, 0.05, 0.3, 0.7, 0.9, 1.1, 1.5, 3.0]))
        base = 500.0 if light.intensity is None else light.intensity
        lights[i] = light.model_copy(update={"intensity": base * factor})
    elif name == "colour":
        colour = tuple(float(x) for x in rng.uniform(0.3, 1.0, 3))
        lights[i] = light.model_copy(update={"color": colour})
    elif name == "switch":
        lights[i] = light.model_copy(update={"enabled": not light.enabled})
    elif name == "shadows":
        lights[i] = light.model_copy(update={"shadows": not light.shadows})
    elif name == "transparency" and isinstance(light, Emitter):
        lights[i] = light.model_copy(update={"transparency": float(rng.uniform(0.0, 1.0))})
    elif name == "shell" and isinstance(light, Emitter):
        # the demo's ball (a unit sphere of 1280 triangles) as the shell, or the exact sphere
        mesh = None if light.shell_mesh else "meshes/ball.ply"
        lights[i] = light.model_copy(update={"shell_mesh": mesh})
    elif name == "cone" and isinstance(light, SpotLight):
        lights[i] = light.model_copy(update={"outer_angle": float(rng.uniform(15.0, 60.0))})
    elif name == "aim":
        d = rng.normal(0.0, 1.0, 3)
        update_aim = {"direction": tuple(float(x) for x in d / np.linalg.norm(d))}
        lights[i] = light.model_copy(update={**update_aim, "roll": float(rng.uniform(0, 360))})
    elif name == "radius":
        lights[i] = light.model_copy(update={"radius": float(rng.choice([0.01, 0.05, 0.3]))})
    elif name == "photometry":
        # the file on (its candela, or scaled to the intensity), or off
        ies = None if light.ies else "downlight.ies"
        intensity = light.intensity if light.intensity is not None else 300.0
        if ies is not None and rng.integers(2):
            intensity = None
        lights[i] = light.model_copy(update={"ies": ies, "intensity": intensity})
    elif name == "kind":
        # the same light id as another kind: a new light to the engine under an old name
        fields = light.model_dump(include={"id", "position", "color", "shadows", "enabled"})
        fields["intensity"] = 100.0
        lights[i] = [PointLight, SpotLight, Emitter][int(rng.integers(3))](**fields)
    elif name == "glare":
        sigma, strength = rng.choice([0.0, 0.5, 1.2, 4.0]), rng.choice([0.0, 0.5, 1.0])
        update["glare"] = Glare(sigma=float(sigma), strength=float(strength))
    elif name == "baked":
        update["baked"] = {
            b: BakedLightState(
                scale=float(rng.choice([0.0, 0.3, 1.0, 2.0])),
                color=tuple(float(x) for x in rng.uniform(0.4, 1.0, 3)),
            )
            for b in state.baked
        }
    elif name == "time":
        update["time"] = float(rng.uniform(0.0, 4.0))
    elif name == "tone":
        update["tone"] = tuple(float(x) for x in rng.uniform(0.2, 0.6, 3))
    update["lights"] = tuple(lights)
    return state.model_copy(update=update)


@pytest.mark.parametrize(
    ("seed", "settings"),
    [
        (11, GpuSettings()),
        (12, GpuSettings()),
        (13, GpuSettings(forward=False)),
        (14, GpuSettings(live_scale=2)),
    ],
    ids=["forward-a", "forward-b", "deferred", "live-scale-2"],
)
def test_a_settled_frame_does_not_depend_on_the_edits_before_it(
    gl: GlContext,
    demo: tuple[Any, ReferenceRelighter, dict[str, list[View]]],
    seed: int,
    settings: GpuSettings,
) -> None:
    bundle, ref, views = demo
    rng = np.random.default_rng(seed)
    state, at, version = demo_state(1.0), "stereo", 0
    with GlEngine(bundle, settings, context=gl) as engine:
        for step in range(24):
            name = EDITS[int(rng.integers(len(EDITS)))]
            state = _edit(rng, state, name)
            if name == "camera":  # another pose, eye count or frame size
                at = str(rng.choice([k for k in views if k != at]))
            # an edit stands one frame (a step of a drag), a few, or long enough to settle
            for _ in range(int(rng.choice([1, 1, 2, 3, 6]))):
                version += 1
                engine.relight(views[at], state.model_copy(update={"version": version}))
            if step % 6 != 5:
                continue
            for _ in range(SETTLE_FRAMES):
                version += 1
                got = engine.relight(views[at], state.model_copy(update={"version": version}))
            settled = engine.stats
            with GlEngine(bundle, settings, context=gl) as fresh:
                for k in range(SETTLE_FRAMES):
                    want = fresh.relight(views[at], state.model_copy(update={"version": k}))
                assert settled.lights_cached == fresh.stats.lights_cached, (step, name)
            assert settled.shadow_tiles_rendered == 0 and settled.illum_map_renders == 0
            for g, w, r, v in zip(got, want, ref.relight(views[at], state), views[at], strict=True):
                a = compare(g, replace(r, image=w), v, state, ref)
                assert a.unexplained == 0 and a.interior_max <= 1, (step, a)
