"""The GL thread leaves Python's interpreter lock to the process's other threads while the
rasteriser works (context.py): moderngl holds it through every call the driver blocks in,
which would stall the server's event loop and every session for most of each frame."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from andon.engine.bench import moving_state
from andon.engine.bundle import load_bundle
from andon.engine.demo import build_demo, demo_state, path_pose, view_poses
from andon.engine.gl import GlContext, GlEngine, GpuSettings
from andon.engine.reference import View

# a fragment shader whose cost per pixel is `u_steps` dependent sines
_VERTEX = """#version 330
void main() {
    vec2 p = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2);
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}"""
_FRAGMENT = """#version 330
uniform int u_steps;
out vec4 o_color;
void main() {
    float x = gl_FragCoord.x * 1e-3;
    for (int i = 0; i < u_steps; ++i) x = sin(x) * 1.01 + 0.3;
    o_color = vec4(x);
}"""


@pytest.fixture(scope="module")
def gl() -> Iterator[GlContext]:
    with GlContext() as context:
        yield context


@pytest.fixture
def fine_switching() -> Iterator[None]:
    """The interpreter offers its lock to waiting threads every 1 ms (default 5 ms), so
    the longest gap a watcher sees is the longest stretch the GL thread keeps it."""
    before = sys.getswitchinterval()
    sys.setswitchinterval(0.001)
    yield
    sys.setswitchinterval(before)


class Watcher:
    """A thread that wakes every 0.5 ms, as an event loop waiting on sockets does, and
    records the gaps between its wake-ups while `on` is set."""

    def __init__(self) -> None:
        self.on = False
        self.gaps: list[float] = []
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        last = time.perf_counter()
        while not self._stop:
            time.sleep(0.0005)
            now = time.perf_counter()
            if self.on:
                self.gaps.append(now - last)
            last = now

    def __enter__(self) -> Watcher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop = True
        self._thread.join()

    def longest_during(self, work: Callable[[], object]) -> tuple[float, float]:
        """(longest gap, duration of `work`) in seconds."""
        self.gaps.clear()
        self.on = True
        t0 = time.perf_counter()
        work()
        took = time.perf_counter() - t0
        self.on = False
        return max(self.gaps, default=took), took


def test_wait_leaves_the_lock_to_other_threads_and_finish_does_not(
    gl: GlContext, fine_switching: None
) -> None:
    ctx = gl.ctx
    prog = ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
    vao = ctx.vertex_array(prog, [])
    target = ctx.texture((512, 512), 4)
    fbo = ctx.framebuffer([target])
    try:
        fbo.use()
        steps = 16
        while True:  # enough work that the wait lasts ≥ 0.1 s on this machine's renderer
            prog["u_steps"].value = steps
            vao.render(vertices=3)
            t0 = time.perf_counter()
            gl.wait()
            if time.perf_counter() - t0 >= 0.1 or steps >= 1 << 22:
                break
            steps *= 4

        def drawn(finish: Callable[[], None]) -> Callable[[], None]:
            def work() -> None:
                vao.render(vertices=3)
                finish()

            return work

        with Watcher() as watcher:
            free, took = watcher.longest_during(drawn(gl.wait))
            held, took_held = watcher.longest_during(drawn(ctx.finish))
        assert took >= 0.05, "the workload is too small to tell"
        # released: the watcher wakes throughout (one frame of scheduling noise aside)
        assert free < 0.25 * took, (free, took)
        # moderngl's finish keeps the lock for the whole wait: the reason for wait()
        assert held > 0.75 * took_held, (held, took_held)
    finally:
        fbo.release()
        target.release()
        vao.release()
        prog.release()


@pytest.mark.parametrize("forward", [True, False], ids=["forward", "deferred"])
def test_frames_leave_the_lock_to_other_threads(
    gl: GlContext, tmp_path: Path, fine_switching: None, forward: bool
) -> None:
    """Every light moving (shadow tiles drawn and sampled), glare in view: while demo frames
    render at 640×480 stereo, another thread is never kept waiting for half a frame
    (without the waits it waits for the whole shading pass)."""
    bundle = load_bundle(build_demo(tmp_path / "demo", lightmap_resolution=64))
    rig = bundle.scene.rig("hmd")
    poses = view_poses(rig, path_pose(bundle.scene.camera_paths[0], 1.0))
    intr = rig.views[0].intrinsics.to_intrinsics()
    image = np.full((intr.height, intr.width, 3), 90, np.uint8)
    views = [View(image, intr, p) for p in poses]
    state = demo_state(1.0)
    with GlEngine(bundle, GpuSettings(forward=forward), context=gl) as engine:
        for k in range(3):  # programs compiled, targets made
            engine.relight(views, moving_state(state, k + 1))
        assert engine.stats.glare and engine.stats.shadow_tiles_rendered > 0
        with Watcher() as watcher:
            runs = [
                watcher.longest_during(lambda k=k: engine.relight(views, moving_state(state, k)))
                for k in range(4, 12)
            ]
    frame = float(np.median([took for _, took in runs]))
    longest = max(gap for gap, _ in runs)
    # measured here: 0.04–0.12 of a frame with the waits, 0.73 without; the 10 ms floor keeps
    # a GPU's frames of a few milliseconds from measuring the scheduler instead
    assert longest < max(0.5 * frame, 0.010), (longest, frame)
