"""When a light that changed counts as stopped: the moment it gets full-resolution shadow
tiles and enters the illuminance maps (or, for a gain, the change joins the map's sum).

Operators' edits arrive at their own pace, not the engine's: the page sends a dragged
light's position about ten times a second, a cue's cross-fade steps ten times a second, so
at 30–60 frames per second a light being dragged stands still for three to six frames
between steps. Counted in frames alone, two frames unchanged would give it full-resolution
tiles and maps at every step, drawn only to be dropped at the next (on two llvmpipe cores
≈ 25–35 ms a step for nothing). So a light counts as stopped after `STILL_FRAMES` frames
unchanged, or, when it changed again within `SETTLE_MAX` frames of its change before (it
is being moved step by step), after twice the frames it held its previous value (at most
`SETTLE_MAX`): a light moved every third frame stays on the moving path until it has stood
for six, and a single edit after a pause still settles after two frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

STILL_FRAMES = 2
# the longest step between changes that still counts as one movement (and so the longest
# wait before a light moved step by step counts as stopped)
SETTLE_MAX = 16


def settle_frames(gap: int | None) -> int:
    """Frames a value must stand to count as stopped, after a change that followed the
    change before by `gap` frames (None: no change before it)."""
    if gap is None or gap > SETTLE_MAX:
        return STILL_FRAMES
    return max(STILL_FRAMES, min(SETTLE_MAX, 2 * gap))


@dataclass(frozen=True)
class Stillness:
    """A value (a light's key, or its gain) and how long it has stood: `frames` frames
    including this one; `gap`: the frames the value before it stood (None: none before)."""

    value: Any
    frames: int = 1
    gap: int | None = None

    def next(self, value: Any) -> Stillness:
        """The record one frame later, with the value of that frame."""
        if value == self.value:
            return Stillness(value, self.frames + 1, self.gap)
        return Stillness(value, 1, self.frames)

    @property
    def settled(self) -> bool:
        """Whether the value counts as stopped (settle_frames)."""
        return self.frames >= settle_frames(self.gap)


def advance(prev: Stillness | None, value: Any) -> Stillness:
    """`prev.next(value)`, or a first record of `value` where there is none."""
    return Stillness(value) if prev is None else prev.next(value)
