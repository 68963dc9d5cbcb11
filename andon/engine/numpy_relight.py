"""A vectorised float32 NumPy/OpenCV relighter on a G-buffer: the baseline `andon bench`
sets beside the GL engine — what a user might write instead.

It evaluates the same per-pixel formula as the engine on the engine's own G-buffer (same
positions, normals, materials, uv) but without shadows (ray casting or shadow maps in NumPy
would cost far more); the illuminance–RGB curves go through the same lookup tables, glare
through `cv2.GaussianBlur`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numpy.typing import NDArray

from andon.engine.bundle import SceneBundle
from andon.engine.geometry import Intrinsics, photometric_frame
from andon.engine.glare import sigma_pixels
from andon.engine.lighting import Emitter, LightingState, SpotLight


class NumpyRelighter:
    """Float32 relighting of side-by-side G-buffers (see the module docstring)."""

    def __init__(self, bundle: SceneBundle, lut_size: int = 1024) -> None:
        self.bundle = bundle
        scene = bundle.scene
        self.responses = [m.response for m in scene.materials]
        luts = [[ch.to_lut(lut_size) for ch in (r.r, r.g, r.b)] for r in self.responses]
        self.fwd = np.array([[x.forward for x in m] for m in luts], dtype=np.float32)
        self.inv = np.array([[x.inverse for x in m] for m in luts], dtype=np.float32)
        self.emax = np.array([[x.e_max for x in m] for m in luts], dtype=np.float32)
        self.warp = np.array([[x.warp for x in m] for m in luts], dtype=np.float32)
        self.default = scene.material_index(scene.default_material)
        ev = []
        for obj in scene.cg_objects:
            e = np.asarray(obj.real_illuminance or scene.cg_real_illuminance, dtype=np.float64)
            f = self.responses[scene.material_index(obj.material)]
            ev.append(f.inverse(f.forward(e[None]))[0])
        self.virtual_cg = np.asarray(ev, dtype=np.float32).reshape(-1, 3)

    @staticmethod
    def _lookup(
        table: NDArray[np.float32], mat: NDArray[np.int64], u: NDArray[np.float32]
    ) -> NDArray[np.float32]:
        n = table.shape[-1] - 1
        x = np.clip(u, 0.0, 1.0) * n
        i = np.minimum(x.astype(np.int64), n - 1)
        f = x - i
        k = np.arange(3)[None, :]
        a = table[mat[:, None], k, i]
        b = table[mat[:, None], k, i + 1]
        return np.asarray(a + (b - a) * f, dtype=np.float32)

    def relight(
        self,
        gbuffer: list[NDArray[np.float32]],
        captured: NDArray[np.uint8],
        state: LightingState,
        intrinsics: Intrinsics,
        eye_width: int,
        origin: NDArray[np.float64],
    ) -> NDArray[np.uint8]:
        """Relit (h, W, 3) uint8 of side-by-side views (W = n · eye_width)."""
        g0, g1, g2 = gbuffer
        h, w = g0.shape[:2]
        layer = (g0[..., 3] + 0.5).astype(np.int64).ravel()
        pos = g0[..., :3].reshape(-1, 3)
        nrm = g1[..., :3].reshape(-1, 3)
        mat = np.where(layer == 0, self.default, (g1[..., 3] + 0.5).astype(np.int64).ravel())
        obj = (g2[..., 2] + 0.5).astype(np.int64).ravel()
        cap = captured.reshape(-1, 3).astype(np.float32)
        e = self._lookup(self.inv, mat, cap / 255.0)
        if len(self.virtual_cg):
            cg = layer == 2
            e[cg] = self.virtual_cg[obj[cg]]
        delta = np.zeros_like(e)
        lit = layer > 0
        p, n = pos[lit], nrm[lit]
        own = np.where(layer[lit] == 3, obj[lit], -1)
        for slot, light in enumerate(state.lights):
            if not light.enabled:
                continue
            lp = (np.asarray(light.position) - origin).astype(np.float32)
            v = lp - p
            d2 = np.einsum("ij,ij->i", v, v)
            d = np.sqrt(d2)
            wv = v / np.maximum(d, 1e-30)[:, None]
            inside = own == slot
            nn = np.where(inside[:, None], -n, n)
            cosi = np.maximum(np.einsum("ij,ij->i", nn, wv), 0.0)
            intensity = np.full(len(p), float(light.intensity or 0.0), dtype=np.float32)
            basis = photometric_frame(light.direction, light.roll).astype(np.float32)
            if light.ies is not None:
                phot = self.bundle.photometry(light.ies)
                local = -wv @ basis
                theta = np.arccos(np.clip(local[:, 2], -1.0, 1.0))
                psi = np.arctan2(local[:, 1], local[:, 0])
                dist = phot.intensity(theta, psi).astype(np.float32)
                peak = float(phot.max_candela)
                intensity = dist if light.intensity is None else dist * (light.intensity / peak)
            if isinstance(light, SpotLight):
                ca = -wv @ basis[:, 2]
                c_out = math.cos(math.radians(light.outer_angle))
                c_in = math.cos(math.radians(light.inner_angle))
                x = np.clip((ca - c_out) / max(c_in - c_out, 1e-12), 0.0, 1.0)
                intensity = intensity * x * x * (3 - 2 * x)
            ev = intensity * cosi / np.maximum(d2, light.radius**2)
            if isinstance(light, Emitter):
                ev = np.where(inside, ev, ev * light.transparency)
            delta[lit] += ev[:, None] * np.asarray(light.color, dtype=np.float32)
        surface = layer == 1
        if self.bundle.scene.baked_lights and surface.any():
            uv = g2[..., :2]
            for baked in self.bundle.scene.baked_lights:
                live = state.baked.get(baked.id)
                gain = np.ones(3) if live is None else live.scale * np.asarray(live.color)
                lm = self.bundle.lightmap(baked.id, state.time).astype(np.float32)
                lh, lw = lm.shape[:2]
                sampled = cv2.remap(
                    lm,
                    uv[..., 0] * lw - 0.5,
                    uv[..., 1] * lh - 0.5,
                    cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE,
                ).reshape(-1, 3)
                delta[surface] += sampled[surface] * gain.astype(np.float32)
        tone = np.asarray(state.tone, dtype=np.float32)
        total = tone * e + np.where(lit[:, None], delta, 0.0)
        u = np.power(np.clip(total / self.emax[mat], 0.0, 1.0), self.warp[mat])
        codes = self._lookup(self.fwd, mat, u).reshape(h, w, 3)
        shell = (layer == 3).reshape(h, w)
        if shell.any() and state.glare.strength > 0:
            sx, sy = sigma_pixels(state.glare.sigma, intrinsics)
            layer_img = np.where(shell[..., None], codes, 0.0).astype(np.float32)
            for x0 in range(0, w, eye_width):
                half = layer_img[:, x0 : x0 + eye_width]
                blurred = cv2.GaussianBlur(
                    half,
                    (0, 0),
                    sigmaX=max(sx, 1e-3),
                    sigmaY=max(sy, 1e-3),
                    borderType=cv2.BORDER_CONSTANT,
                )
                codes[:, x0 : x0 + eye_width] += state.glare.strength * blurred
        return np.clip(np.rint(codes), 0, 255).astype(np.uint8)
