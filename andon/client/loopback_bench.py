"""End-to-end benchmark on loopback: the HMD client streaming the demo scene's synthetic
stereo frames to `andon serve`, frames per second and round-trip latency (p50/p95/p99) with
the GL engine relighting, beside the codec-only floor (the `null` renderer: the same frames
decoded, queued, encoded and sent back without relighting)."""

from __future__ import annotations

import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

from andon import protocol as p
from andon.client.capture import SyntheticSource
from andon.client.demo_source import DemoCaptures, DemoPoses
from andon.client.streaming import CallbackSink, RelitFrame, StreamClient
from andon.engine.bundle import load_bundle


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _serve(scene: Path, renderer: str, data: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = _free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "andon",
            "serve",
            "--scene",
            str(scene),
            "--port",
            str(port),
            "--data-dir",
            str(data),
            "--renderer",
            renderer,
            "--log-level",
            "warning",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            with urllib.request.urlopen(base + "/api/health", timeout=2) as r:
                if r.status == 200:
                    return proc, base
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"`andon serve --renderer {renderer}` did not come up")
        time.sleep(0.2)


def _stream(
    base: str, captures: DemoCaptures, views: tuple[p.ViewSpec, ...], frames: int
) -> tuple[list[tuple[float, RelitFrame]], int]:
    got: list[tuple[float, RelitFrame]] = []
    source = SyntheticSource(captures.render, fps=120.0)
    poses = DemoPoses(captures, lambda: source.epoch)
    hello = p.Hello(role="hmd", views=views, max_in_flight=2)
    sink = CallbackSink(lambda r: got.append((time.monotonic(), r)))
    client = StreamClient(
        base.replace("http", "ws") + "/ws/stream",
        source,
        poses,
        hello,
        sink,
        view_names=captures.names,
        max_frames=frames,
    )
    with source, client:
        client.wait(timeout=600)
    return got, client.stats.dropped


def run_loopback(
    scene: Path, frames: int = 120, warmup: int = 20, renderers: tuple[str, ...] = ("gl", "null")
) -> dict[str, Any]:
    """Stream `warmup + frames` stereo frames per renderer; returns fps and latency rows."""
    bundle = load_bundle(scene)
    captures = DemoCaptures(bundle, keyframes=4)
    views = tuple(
        p.ViewSpec(n, i.fx, i.fy, i.cx, i.cy, i.width, i.height)
        for n, i in zip(captures.names, captures.intrinsics, strict=True)
    )
    rows = []
    for renderer in renderers:
        with tempfile.TemporaryDirectory(prefix="andon-bench-") as data:
            proc, base = _serve(scene.parent, renderer, Path(data))
            try:
                got, dropped = _stream(base, captures, views, warmup + frames)
            finally:
                proc.terminate()
                proc.wait(timeout=30)
        timed = got[warmup:]
        rtt = np.array([r.rtt_ms for _, r in timed])
        span = timed[-1][0] - timed[0][0] if len(timed) > 1 else float("nan")
        rows.append(
            {
                "renderer": renderer,
                "resolution": [views[0].width, views[0].height],
                "frames": len(timed),
                "fps": (len(timed) - 1) / span if span > 0 else float("nan"),
                "rtt_ms_p50": float(np.percentile(rtt, 50)),
                "rtt_ms_p95": float(np.percentile(rtt, 95)),
                "rtt_ms_p99": float(np.percentile(rtt, 99)),
                "server_render_ms_median": float(
                    np.median([r.timings.render_ms for _, r in timed])
                ),
                "dropped": dropped,
            }
        )
    return {"rows": rows}
