"""Baked global illumination with Radiance (DESIGN.md §1, step 3 of preprocessing).

- `radiance`: the scene as Radiance input (geometry, diffuse materials, area lights, real-time
  lights, IES luminaires through `ies2rad`) written to a folder a person can re-run by hand.
- `lightmap_bake`: lightmaps of baked lights with `rtrace -I` at the surface texels,
  resumable, stored with the scene (`andon bake`).
- `keyframes`: keyframed bakes of pre-scripted area-light animations.
- `views`: the seed's path: irradiance pictures from known views re-projected into the
  lightmap.
- `truth`: the ground-truth mode (`andon truth`): one view rendered in Radiance beside the
  real-time result.
- `accuracy`: the numbers of docs/baking.md (`python -m andon.engine.bake.accuracy`).

Submodules are imported on use; importing this package loads nothing heavy.
"""

from __future__ import annotations
