"""The demo scene as a simulated HMD: synthetic captured stereo frames and the camera
path's poses, so the whole loop runs with no camera, tracker or GPU.

Captures are rendered by the float64 reference (seconds each), so `DemoCaptures` renders
`keyframes` frames along the path once, ahead of time, and plays the nearest one at each
moment; the poses sent with a frame are those it was rendered for, so a relit frame has a
known ground truth.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import SceneBundle
from andon.engine.demo import path_pose, view_poses
from andon.engine.geometry import Intrinsics, Pose


@dataclass(frozen=True)
class DemoFrame:
    time: float
    images: tuple[NDArray[np.uint8], NDArray[np.uint8]]
    poses: tuple[Pose, Pose]


class DemoCaptures:
    """Pre-rendered synthetic captures of a scene's first camera path, both eyes.

    scale : resolution factor of the rig's intrinsics. `render(t)` (for `SyntheticSource`)
    returns the frame nearest `t` modulo the path's duration; `pose_at(t, camera)` the pose
    it was rendered from, so the poses and images always agree.
    """

    def __init__(
        self,
        bundle: SceneBundle,
        keyframes: int = 8,
        scale: float = 1.0,
        progress: Callable[[float], None] | None = None,
    ) -> None:
        from andon.engine.reference import ReferenceRelighter

        scene = bundle.scene
        self.path = scene.camera_paths[0]
        self.rig = scene.rig(self.path.rig)
        self.names = tuple(v.name for v in self.rig.views)
        if len(self.names) != 2:
            raise ValueError(f"expected a stereo rig, got {len(self.names)} views")
        self.intrinsics: list[Intrinsics] = [
            v.intrinsics.to_intrinsics().scaled(scale) for v in self.rig.views
        ]
        self.duration = self.path.keys[-1].time - self.path.keys[0].time
        ref = ReferenceRelighter(bundle)
        self.frames: list[DemoFrame] = []
        for k in range(keyframes):
            t = self.path.keys[0].time + self.duration * k / max(keyframes, 1)
            poses = view_poses(self.rig, path_pose(self.path, t))
            images = tuple(ref.capture(i, p) for i, p in zip(self.intrinsics, poses, strict=True))
            self.frames.append(DemoFrame(t, (images[0], images[1]), (poses[0], poses[1])))
            if progress is not None:
                progress((k + 1) / keyframes)

    def frame_at(self, t: float) -> DemoFrame:
        period = self.duration if self.duration > 0 else 1.0
        k = round((t % period) / period * len(self.frames)) % len(self.frames)
        return self.frames[k]

    def render(self, t: float) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
        return self.frame_at(t).images

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.names


class DemoPoses:
    """The poses of `DemoCaptures` as a pose source: times are capture times on the
    monotonic clock, made relative to the synthetic source's `epoch`."""

    def __init__(self, captures: DemoCaptures, epoch: Callable[[], float | None]) -> None:
        self.captures = captures
        self._epoch = epoch

    @property
    def cameras(self) -> tuple[str, ...]:
        return self.captures.names

    def pose_at(self, t: float, camera: str = "left") -> Pose:
        frame = self.captures.frame_at(t - (self._epoch() or 0.0))
        return frame.poses[self.captures.names.index(camera)]

    def close(self) -> None:
        pass
