"""Photometric distributions (IES LM-63): intensity lookup, flux, tilt and GPU tables.

`Photometry` holds one parsed luminaire; `load_ies` / `parse_ies` make one from a file
(the parser itself is `andon.engine.ies`). Units: candela, lumens, metres; angles are
degrees in the stored angle lists (`*_deg`) and radians in every method.

Light frame
-----------
All lookups use one frame attached to the light. The photometric axis is local +z (θ = 0:
for type C the nadir, the direction a downlight points); ψ is the azimuth about it,
ψ = 0 along local +x, ψ = 90° along local +y (ψ = atan2(y, x)). Directions are
``(sin θ cos ψ, sin θ sin ψ, cos θ)``. How the frame sits in the world is the caller's:
`andon.engine.geometry.photometric_frame` embeds it with y = x × z, which makes the
type C angles counter-clockwise seen from above a downlight and the type A/B horizontal
angles clockwise seen from above a floodlight aimed at the horizon, as LM-63 defines them.

- **Type C** (1): V (vertical angle) = θ and H (horizontal angle) = ψ. Horizontal
  symmetries are unfolded: one plane = axially symmetric; 0–90° = symmetric in each
  quadrant (mirrors in the 0–180° and 90–270° planes); 0–180° = bilateral about the
  0–180° plane; 90–270° = bilateral about the 90–270° plane; 0–360° = none (a last plane
  short of 360° is joined to the 0° plane across the gap). Directions outside the measured
  vertical range (θ > 90° for a 0–90° file, θ < 90° for a 90–180° one) have 0 cd.
- **Type B** (2, floodlights): the polar axis is horizontal (local x, where H = ±90°); a
  direction is ``(sin H, cos H sin V, cos H cos V)``, so V (elevation) turns about local x
  and H is the lateral angle, positive toward +x. Local +y is up (V = +90°). A file whose
  horizontal angles start at 0 is laterally symmetric (H → |H|). LM-63 limits both angle
  sets to [-90°, 90°], the hemisphere in front of the luminaire (z ≥ 0); behind it, and
  below V = 0 when the vertical angles start at 0, the intensity is 0.
- **Type A** (3): the polar axis is vertical (local y, where V = ±90°); a direction is
  ``(cos V sin H, sin V, cos V cos H)``. Same symmetry and range rules as type B.

Interpolation is bilinear in the two file angles (for type C in (θ, ψ), ψ periodic) and
exact at the measured points.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from andon.engine.errors import InputError

F64 = NDArray[np.float64]
PhotometricType = Literal["A", "B", "C"]
Symmetry = Literal["axial", "quadrant", "bilateral", "bilateral-90-270", "none"]

FEET_TO_METRES = 0.3048
_TOL_DEG = 1e-4  # angles in a file closer than this (degrees) are the same angle
_TOL_RAD = math.radians(_TOL_DEG)
# radians: a direction this far outside a file's polar range still reads its end value
IES_ANGLE_TOLERANCE = _TOL_RAD
_TWO_PI = 2.0 * math.pi


class IesError(InputError):
    """A malformed or unusable IES LM-63 file.

    `where` names the file and, when known, the line ("1.IES line 14"); `line` is that
    line number (1-based) or None.
    """

    def __init__(self, message: str, where: str | None = None, line: int | None = None) -> None:
        self.line = line
        super().__init__(message, where)


class IntensityTable(NamedTuple):
    """A light's intensity sampled for a GPU texture.

    values: (n_psi, n_theta) float32, cd. Node (j, i) is at θ_i = i·π/(n_theta − 1) and
        ψ_j = 2π·j/n_psi (θ includes both poles, ψ is periodic and excludes 2π). As a
        texture of width n_theta: u = (θ/π·(n_theta − 1) + 0.5)/n_theta with clamp-to-edge,
        v = (ψ/2π·n_psi + 0.5)/n_psi with repeat, linear filtering.
    max_relative_error: the largest |bilinear(table) − intensity| over a grid 4× denser in
        each angle, divided by `max_candela` (float32 rounding included).
    """

    values: NDArray[np.float32]
    max_relative_error: float


def _frozen(a: ArrayLike, ndim: int, name: str) -> F64:
    out = np.array(a, dtype=np.float64)
    if out.ndim != ndim:
        raise ValueError(f"{name}: expected a {ndim}-d array, got shape {out.shape}")
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class TiltData:
    """Lamp output against tilt (LM-63 TILT=INCLUDE or TILT=<file>).

    geometry: lamp-to-luminaire geometry, 1 = lamp vertical (base up or down) when the
        luminaire is in its photometric orientation, 2 = lamp horizontal and stays
        horizontal when the luminaire tilts, 3 = lamp horizontal and tilts with it.
    angles_deg: (n,) increasing tilt angles, degrees.
    factors: (n,) lamp output multipliers at those angles.
    """

    geometry: int
    angles_deg: F64
    factors: F64

    def __post_init__(self) -> None:
        object.__setattr__(self, "angles_deg", _frozen(self.angles_deg, 1, "angles_deg"))
        object.__setattr__(self, "factors", _frozen(self.factors, 1, "factors"))
        if self.geometry not in (1, 2, 3):
            raise ValueError(f"tilt geometry must be 1, 2 or 3, got {self.geometry}")
        if self.angles_deg.shape != self.factors.shape or len(self.angles_deg) == 0:
            raise ValueError("tilt angles and factors must be non-empty and of equal length")

    def factor(self, tilt: ArrayLike) -> F64:
        """Multiplier at tilt angle(s) `tilt` (radians, any shape).

        As Radiance's tilt.cal (``tilt_ang2 = tri(tilt_ang, 90)``), when the table stops at
        or below 90° an angle past 90° is folded back (t → 180° − t: base up and base down
        read alike). The factors are interpolated linearly and held at the end values
        outside the table (Radiance extrapolates one step then tapers; a clamp cannot
        invent output).
        """
        t = np.degrees(np.abs(np.asarray(tilt, dtype=np.float64)))
        if self.angles_deg[-1] <= 90.0 + _TOL_DEG:
            t = np.where(t > 90.0, 180.0 - t, t)
        return np.asarray(np.interp(t, self.angles_deg, self.factors), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Photometry:
    """One luminaire's photometric data, as read from an LM-63 file.

    Angles in degrees as in the file; lengths in metres (feet converted); candela with
    the scale factors applied (`candela_scale`). The dataclass is frozen and its arrays
    are read-only.

    source: file name or label used in messages.
    version: "LM-63-1986", "LM-63-1991", "LM-63-1995", "LM-63-2002" or "LM-63-2019".
    photometric_type: "C" (1), "B" (2) or "A" (3).
    vertical_angles_deg: (n_vertical,) increasing.
    horizontal_angles_deg: (n_horizontal,) increasing.
    candela: (n_horizontal, n_vertical) cd, row j for horizontal angle j, multiplied by
        `candela_scale`; the untilted luminaire (see `tilt_multiplier`).
    n_lamps, lumens_per_lamp: rated lamps; lumens_per_lamp = -1 means absolute photometry.
    candela_multiplier, ballast_factor: the file's factors, both applied to `candela`.
    ballast_line_value2: second number of the ballast line as written: the "ballast-lamp
        photometric factor" of LM-63-1986/1991 (applied), "future use" in 1995/2002 (not
        applied, as in ies2rad), the file-generation type in 2019 (not a factor).
    file_generation_type: LM-63-2019 only, the token as written (e.g. "1.10000"); else None.
    input_watts: W.
    units_type: 1 = feet, 2 = metres (of the luminous opening in the file).
    width_m, length_m, height_m: luminous opening, metres; negative values keep LM-63's
        meaning (round or other shapes).
    keywords: "[KEY] value" lines, [MORE] continuations and repeated keys joined with "\\n".
    header_lines: every non-blank line between the version line and TILT=, as read.
    tilt_spec: "NONE", "INCLUDE" or the file name after TILT=.
    tilt: the tilt table, or None for TILT=NONE.
    """

    source: str
    version: str
    photometric_type: PhotometricType
    vertical_angles_deg: F64
    horizontal_angles_deg: F64
    candela: F64
    n_lamps: int = 1
    lumens_per_lamp: float = -1.0
    candela_multiplier: float = 1.0
    ballast_factor: float = 1.0
    ballast_line_value2: float = 1.0
    file_generation_type: str | None = None
    input_watts: float = 0.0
    units_type: int = 2
    width_m: float = 0.0
    length_m: float = 0.0
    height_m: float = 0.0
    keywords: Mapping[str, str] = field(default_factory=dict)
    header_lines: tuple[str, ...] = ()
    tilt_spec: str = "NONE"
    tilt: TiltData | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "vertical_angles_deg", _frozen(self.vertical_angles_deg, 1, "vertical"))
        set_(self, "horizontal_angles_deg", _frozen(self.horizontal_angles_deg, 1, "horizontal"))
        set_(self, "candela", _frozen(self.candela, 2, "candela"))
        set_(self, "keywords", MappingProxyType(dict(self.keywords)))
        shape = (len(self.horizontal_angles_deg), len(self.vertical_angles_deg))
        if self.candela.shape != shape:
            raise ValueError(f"candela: expected shape {shape}, got {self.candela.shape}")
        problem = angle_range_problem(
            self.photometric_type, self.vertical_angles_deg, self.horizontal_angles_deg
        )
        if problem:
            raise ValueError(problem)

    # ----------------------------------------------------------------- derived numbers

    @property
    def is_absolute(self) -> bool:
        """True for absolute photometry (lumens per lamp = -1)."""
        return self.lumens_per_lamp < 0

    @property
    def lamp_lumens(self) -> float | None:
        """Total rated lamp lumens (n_lamps × lumens per lamp), None for absolute photometry."""
        return None if self.is_absolute else self.n_lamps * self.lumens_per_lamp

    @property
    def ballast_lamp_factor(self) -> float:
        """The ballast-lamp photometric factor applied: `ballast_line_value2` for
        LM-63-1986/1991, else 1 (ies2rad does the same)."""
        if self.version in ("LM-63-1986", "LM-63-1991"):
            return self.ballast_line_value2
        return 1.0

    @property
    def candela_scale(self) -> float:
        """Factor applied to the file's candela values: multiplier × ballast factor ×
        ballast-lamp factor (the factors ies2rad applies)."""
        return self.candela_multiplier * self.ballast_factor * self.ballast_lamp_factor

    @property
    def units(self) -> str:
        """Units of the luminous opening in the file: "feet" or "metres"."""
        return "feet" if self.units_type == 1 else "metres"

    @cached_property
    def symmetry(self) -> Symmetry:
        """Horizontal symmetry: "axial", "quadrant", "bilateral", "bilateral-90-270" or
        "none". Types A and B are "bilateral" (lateral symmetry) or "none"."""
        sym = _classify_horizontal(self.photometric_type, self.horizontal_angles_deg)
        assert sym is not None  # checked in __post_init__
        return sym

    @cached_property
    def max_candela(self) -> float:
        """Largest candela value of the table (cd); the interpolant never exceeds it."""
        return float(self.candela.max())

    @cached_property
    def total_lumens(self) -> float:
        """Luminous flux (lm): ∮ I dΩ of `intensity` over the whole sphere, symmetry unfolded.

        The bilinear interpolant is integrated exactly, cell by cell: linear in the
        azimuthal angle, and for the polar angle t (θ for type C with weight sin t, H for
        type B and V for type A with weight cos t) the closed forms of ∫ (linear) · sin t dt
        or cos t dt. So it equals the integral of what `intensity` returns to float64
        round-off (relative error ~1e-12); how well that interpolant represents the
        luminaire depends on the file's angle spacing. Tilt is not included.
        """
        lat, lon, table, weight_fn, factor = self._integration_layout()
        w_lat = _polar_weights(lat, weight_fn)
        if len(lon) == 1:
            return float(factor * (table[0] @ w_lat))
        w_lon = _trapezoid_weights(lon)
        return float(factor * (w_lon @ table @ w_lat))

    def _integration_layout(self) -> tuple[F64, F64, F64, str, float]:
        """(polar nodes rad, azimuth nodes rad, table (n_azimuth, n_polar), weight, factor)."""
        v = np.radians(self.vertical_angles_deg)
        h = np.radians(self.horizontal_angles_deg)
        if self.photometric_type == "C":
            sym = self.symmetry
            if sym == "axial":
                return v, h[:1], self.candela, "sin", _TWO_PI
            if sym == "none":
                lon, table = _wrap_periodic(h, self.candela)
                return v, lon, table, "sin", 1.0
            return v, h, self.candela, "sin", {"quadrant": 4.0}.get(sym, 2.0)
        factor = 2.0 if self.symmetry == "bilateral" else 1.0
        if self.photometric_type == "B":  # polar angle H (rows), azimuth V (columns)
            return h, v, np.ascontiguousarray(self.candela.T), "cos", factor
        return v, h, self.candela, "cos", factor  # type A: polar V, azimuth H

    @property
    def luminaire_efficiency(self) -> float | None:
        """total_lumens / lamp_lumens for relative photometry, None for absolute."""
        rated = self.lamp_lumens
        return None if rated is None or rated <= 0 else self.total_lumens / rated

    # ----------------------------------------------------------------------- lookups

    def intensity(self, theta: ArrayLike, psi: ArrayLike) -> F64:
        """Luminous intensity (cd) toward light-frame direction (θ, ψ), radians.

        theta: polar angle from the photometric axis (local +z), any shape; values outside
            [0, π] are taken as the direction they name.
        psi: azimuth from local +x toward +y, broadcast against theta; any real value.
        Returns float64 of the broadcast shape; NaN where an input is NaN.
        """
        t, p = np.broadcast_arrays(
            np.asarray(theta, dtype=np.float64), np.asarray(psi, dtype=np.float64)
        )
        if self.photometric_type == "C" and np.all((t >= 0.0) & (t <= math.pi)):
            return self._lookup_c(t, p)
        st = np.sin(t)
        dirs = np.stack([st * np.cos(p), st * np.sin(p), np.cos(t)], axis=-1)
        return self.intensity_local(dirs)

    def intensity_local(self, dirs: ArrayLike) -> F64:
        """Luminous intensity (cd) toward light-frame directions `dirs` (..., 3).

        The vectors need not be unit length (only their direction is used); the zero
        vector reads as θ = 0. Returns float64 of shape dirs.shape[:-1].
        """
        d = np.asarray(dirs, dtype=np.float64)
        if d.shape[-1:] != (3,):
            raise ValueError(f"dirs: expected shape (..., 3), got {d.shape}")
        x, y, z = d[..., 0], d[..., 1], d[..., 2]
        kind = self.photometric_type
        if kind == "C":
            return self._lookup_c(np.arctan2(np.hypot(x, y), z), np.arctan2(y, x))
        if kind == "B":
            polar, azimuth = np.arctan2(x, np.hypot(y, z)), np.arctan2(y, z)  # H, V
            table = self.candela.T
            polar_nodes, azimuth_nodes = self.horizontal_angles_deg, self.vertical_angles_deg
        else:
            polar, azimuth = np.arctan2(y, np.hypot(x, z)), np.arctan2(x, z)  # V, H
            table = self.candela
            polar_nodes, azimuth_nodes = self.vertical_angles_deg, self.horizontal_angles_deg
        if self.symmetry == "bilateral":  # lateral symmetry: H -> |H|
            if kind == "B":
                polar = np.abs(polar)
            else:
                azimuth = np.abs(azimuth)
        return _bilinear(
            np.radians(polar_nodes), np.radians(azimuth_nodes), table, polar, azimuth, True
        )

    def _lookup_c(self, theta: F64, psi: F64) -> F64:
        v = np.radians(self.vertical_angles_deg)
        h = np.radians(self.horizontal_angles_deg)
        sym = self.symmetry
        if sym == "axial":
            return _bilinear(v, h[:1], self.candela, theta, np.zeros_like(psi), False, psi)
        p = np.mod(psi, _TWO_PI)
        table = self.candela
        if sym == "quadrant":
            p = np.mod(p, math.pi)
            p = np.where(p > 0.5 * math.pi, math.pi - p, p)
        elif sym == "bilateral":
            p = np.where(p > math.pi, _TWO_PI - p, p)
        elif sym == "bilateral-90-270":
            p = np.where(p < 0.5 * math.pi, math.pi - p, p)
            p = np.where(p > 1.5 * math.pi, 3.0 * math.pi - p, p)
        else:
            h, table = _wrap_periodic(h, table)
        return _bilinear(v, h, table, theta, p, False, psi)

    # -------------------------------------------------------------------- GPU table

    def to_table(self, n_theta: int = 181, n_psi: int = 360) -> IntensityTable:
        """Sample `intensity` on a uniform (θ, ψ) grid for a GPU texture.

        n_theta ≥ 2 nodes over θ ∈ [0, π] (both ends), n_psi ≥ 1 over ψ ∈ [0, 2π).
        Returns the (n_psi, n_theta) float32 table and its worst interpolation error
        relative to `max_candela` (see `IntensityTable`).
        """
        if n_theta < 2 or n_psi < 1:
            raise ValueError(f"to_table needs n_theta >= 2 and n_psi >= 1, got {n_theta}, {n_psi}")
        theta = np.linspace(0.0, math.pi, n_theta)
        psi = np.arange(n_psi) * (_TWO_PI / n_psi)
        values = self.intensity(theta[None, :], psi[:, None]).astype(np.float32)
        return IntensityTable(values, self._table_error(values))

    def _table_error(self, values: NDArray[np.float32], dense: int = 4) -> float:
        peak = self.max_candela
        if peak <= 0.0:
            return 0.0
        n_psi, n_theta = values.shape
        table = values.astype(np.float64)
        theta = np.linspace(0.0, math.pi, dense * (n_theta - 1) + 1)
        ti = theta / math.pi * (n_theta - 1)
        i0 = np.minimum(ti.astype(np.int64), n_theta - 2)
        ft = ti - i0
        worst = 0.0
        psi_all = np.arange(dense * n_psi) * (_TWO_PI / (dense * n_psi))
        for start in range(0, len(psi_all), 256):  # bounded memory for large tables
            psi = psi_all[start : start + 256]
            pj = psi / _TWO_PI * n_psi
            j0 = np.floor(pj).astype(np.int64) % n_psi
            fp = (pj - np.floor(pj))[:, None]
            j1 = (j0 + 1) % n_psi
            row0 = table[j0][:, i0] * (1 - ft) + table[j0][:, i0 + 1] * ft
            row1 = table[j1][:, i0] * (1 - ft) + table[j1][:, i0 + 1] * ft
            approx = row0 * (1 - fp) + row1 * fp
            exact = self.intensity(theta[None, :], psi[:, None])
            worst = max(worst, float(np.max(np.abs(approx - exact))))
        return worst / peak

    # -------------------------------------------------------------------------- tilt

    @property
    def lamp_axis_local(self) -> F64 | None:
        """The lamp axis in the light frame for the tilt geometry, None without tilt data.

        Geometry 1: the luminaire's vertical axis in its photometric orientation (−z for
        type C, whose axis points down; +y for types A and B, aimed at the horizon).
        Geometry 2: local +x (ies2rad's lamp "horizontal in the 0° plane"). Geometry 3:
        local +y for type C (ies2rad's "90° plane"), local +z (along the beam, so it
        tilts as the floodlight is aimed up or down about x) for types A and B.
        """
        if self.tilt is None:
            return None
        up = (0.0, 0.0, -1.0) if self.photometric_type == "C" else (0.0, 1.0, 0.0)
        third = (0.0, 1.0, 0.0) if self.photometric_type == "C" else (0.0, 0.0, 1.0)
        axis = {1: up, 2: (1.0, 0.0, 0.0), 3: third}[self.tilt.geometry]
        return np.array(axis, dtype=np.float64)

    def tilt_angle(self, world_from_light: ArrayLike) -> float:
        """Tilt angle (radians) that indexes the tilt table for a mounted luminaire.

        world_from_light: (3, 3), columns = world directions of local x, y, z (as
        `geometry.photometric_frame` returns; world +Z is up).
        Following ies2rad / tilt.cal, the angle is that of the lamp axis
        (`lamp_axis_local`) from the world vertical: acos of its Z component for
        geometry 1 (0 in the photometric orientation, 180° upside down), and for the
        horizontal lamps (2, 3) from |Z|, so 90° when the lamp lies horizontal. (tilt.cal
        measures horizontal lamps in the projection on one vertical plane; the two agree
        when the luminaire tilts within that plane.) 0 without tilt data.
        """
        axis = self.lamp_axis_local
        if axis is None:
            return 0.0
        r = np.asarray(world_from_light, dtype=np.float64)
        if r.shape != (3, 3):
            raise ValueError(f"world_from_light: expected shape (3, 3), got {r.shape}")
        a = r @ axis
        n = float(np.linalg.norm(a))
        cz = a[2] / n if n > 0 else 1.0
        assert self.tilt is not None
        if self.tilt.geometry != 1:
            cz = abs(cz)
        return math.acos(min(1.0, max(-1.0, cz)))

    def tilt_multiplier(self, world_from_light: ArrayLike) -> float:
        """Scalar multiplier on the whole distribution for a luminaire mounted with
        orientation `world_from_light` (see `tilt_angle`); 1.0 without tilt data.

        As in ies2rad, the tilt factor depends on how the luminaire is mounted, not on the
        direction of emission: the candela table stays as measured and is scaled as a whole.
        """
        if self.tilt is None:
            return 1.0
        return float(self.tilt.factor(self.tilt_angle(world_from_light)))


# ------------------------------------------------------------------- angle ranges


def _same(a: float, b: float) -> bool:
    return abs(a - b) <= _TOL_DEG


def _classify_horizontal(kind: str, h: F64) -> Symmetry | None:
    """The symmetry a set of horizontal angles (degrees) means, None when not legal."""
    if len(h) == 0:
        return None
    first, last = float(h[0]), float(h[-1])
    if kind != "C":
        if _same(last, 90.0) and len(h) >= 2:
            if _same(first, 0.0):
                return "bilateral"
            if _same(first, -90.0):
                return "none"
        return None
    if len(h) == 1:
        return "axial" if _same(first, 0.0) else None
    if _same(first, 0.0):
        if _same(last, 90.0):
            return "quadrant"
        if _same(last, 180.0):
            return "bilateral"
        largest_step = float(np.max(np.diff(h)))
        if 180.0 < last <= 360.0 + _TOL_DEG and 360.0 - last <= largest_step + _TOL_DEG:
            return "none"
    if _same(first, 90.0) and _same(last, 270.0):
        return "bilateral-90-270"
    return None


def angle_range_problem(kind: str, v: ArrayLike, h: ArrayLike) -> str | None:
    """Why vertical angles `v` and horizontal angles `h` (degrees) are not a legal LM-63
    layout for photometric type `kind` ("A", "B", "C"), or None if they are.

    Both must increase strictly. Type C: vertical from 0 or 90 to 90 or 180; horizontal
    one of [0], 0–90, 0–180, 90–270, 0–360 (0 to a last angle past 180 with the gap to
    360 no wider than the widest step). Types A and B: both from -90 or 0 to 90.
    """
    va = np.asarray(v, dtype=np.float64)
    ha = np.asarray(h, dtype=np.float64)
    for name, a in (("vertical", va), ("horizontal", ha)):
        if not np.all(np.isfinite(a)):
            return f"{name} angles must be finite numbers"
        if len(a) > 1 and np.any(np.diff(a) <= 0):
            return f"{name} angles must increase"
    if len(va) < 2:
        return f"expected at least 2 vertical angles, got {len(va)}"
    if len(ha) < 1:
        return "expected at least 1 horizontal angle, got 0"
    v0, v1 = float(va[0]), float(va[-1])
    h0, h1 = float(ha[0]), float(ha[-1])
    if kind == "C":
        if not (any(_same(v0, a) for a in (0.0, 90.0)) and any(_same(v1, a) for a in (90, 180))):
            return (
                "type C vertical angles must start at 0 or 90 and end at 90 or 180 degrees, "
                f"got {v0:g} to {v1:g}"
            )
        if _classify_horizontal(kind, ha) is None:
            return (
                "type C horizontal angles must be 0 alone, 0 to 90, 0 to 180, 90 to 270 or "
                f"0 to 360 degrees, got {h0:g} to {h1:g} ({len(ha)} angles)"
            )
        return None
    if kind not in ("A", "B"):
        return f"unknown photometric type {kind!r}"
    if not (any(_same(v0, a) for a in (-90.0, 0.0)) and _same(v1, 90.0)):
        return (
            f"type {kind} vertical angles must start at -90 or 0 and end at 90 degrees, "
            f"got {v0:g} to {v1:g}"
        )
    if _classify_horizontal(kind, ha) is None:
        return (
            f"type {kind} horizontal angles must start at -90 or 0 and end at 90 degrees, "
            f"got {h0:g} to {h1:g} ({len(ha)} angles)"
        )
    return None


# --------------------------------------------------------------- interpolation


def _wrap_periodic(h: F64, table: F64) -> tuple[F64, F64]:
    """Azimuth nodes closed at 2π (the first plane repeated) unless the file has 360°."""
    if abs(h[-1] - _TWO_PI) <= _TOL_RAD:
        return h, table
    return np.append(h, h[0] + _TWO_PI), np.vstack([table, table[:1]])


def _cell(nodes: F64, x: F64) -> tuple[NDArray[np.intp], F64]:
    """Index of the cell [nodes[i], nodes[i+1]] holding x (clipped) and the fraction."""
    xc = np.clip(x, nodes[0], nodes[-1])
    i = np.clip(np.searchsorted(nodes, xc, side="right") - 1, 0, len(nodes) - 2)
    f = (xc - nodes[i]) / (nodes[i + 1] - nodes[i])
    return i, f


def _bilinear(
    polar_nodes: F64,
    azimuth_nodes: F64,
    table: F64,
    polar: F64,
    azimuth: F64,
    zero_outside_azimuth: bool,
    nan_probe: F64 | None = None,
) -> F64:
    """Bilinear interpolation of table (n_azimuth, n_polar) at (polar, azimuth), radians.

    0 outside the polar range (and outside the azimuth range if `zero_outside_azimuth`,
    else the azimuth is clipped into range); NaN where polar, azimuth or nan_probe is NaN.
    """
    inside = (polar >= polar_nodes[0] - _TOL_RAD) & (polar <= polar_nodes[-1] + _TOL_RAD)
    if zero_outside_azimuth:
        inside &= (azimuth >= azimuth_nodes[0] - _TOL_RAD) & (
            azimuth <= azimuth_nodes[-1] + _TOL_RAD
        )
    i, t = _cell(polar_nodes, polar)
    # a + t·(b − a): exact at the nodes and for constant data
    if len(azimuth_nodes) == 1:
        row = table[0]
        value = row[i] + t * (row[i + 1] - row[i])
    else:
        j, u = _cell(azimuth_nodes, azimuth)
        lo = table[j, i] + t * (table[j, i + 1] - table[j, i])
        hi = table[j + 1, i] + t * (table[j + 1, i + 1] - table[j + 1, i])
        value = lo + u * (hi - lo)
    out = np.where(inside, value, 0.0)
    bad = np.isnan(polar) | np.isnan(azimuth)
    if nan_probe is not None:
        bad |= np.isnan(nan_probe)
    return np.asarray(np.where(bad, np.nan, out), dtype=np.float64)


def _polar_weights(nodes: F64, kind: str) -> F64:
    """w_i with Σ w_i f_i = ∫ f(t) s(t) dt exactly for f piecewise linear on `nodes`
    (radians), s = sin or cos."""
    a, b = nodes[:-1], nodes[1:]
    h = b - a
    if kind == "sin":  # ∫ (b−t)/h sin t, ∫ (t−a)/h sin t
        mean = (np.sin(b) - np.sin(a)) / h
        w_left, w_right = np.cos(a) - mean, mean - np.cos(b)
    else:  # ∫ (b−t)/h cos t, ∫ (t−a)/h cos t
        mean = (np.cos(a) - np.cos(b)) / h
        w_left, w_right = mean - np.sin(a), np.sin(b) - mean
    w = np.zeros_like(nodes)
    w[:-1] += w_left
    w[1:] += w_right
    return w


def _trapezoid_weights(nodes: F64) -> F64:
    """Exact weights for ∫ f for f piecewise linear on `nodes`."""
    h = np.diff(nodes)
    w = np.zeros_like(nodes)
    w[:-1] += 0.5 * h
    w[1:] += 0.5 * h
    return w


# ------------------------------------------------------------------ file loading


def axial_ies_text(
    angles_deg: ArrayLike, candela: ArrayLike, keywords: Sequence[str] = ("[TEST] andon",)
) -> str:
    """LM-63-2002 file text of an axially symmetric type C distribution: `candela` (cd) at
    the polar `angles_deg` (0–90 or 0–180, or 90–180), absolute photometry, with the
    keyword lines `keywords` (e.g. "[MANUFAC] …"), CRLF line ends."""
    a = np.asarray(angles_deg, dtype=np.float64).ravel()
    c = np.asarray(candela, dtype=np.float64).ravel()
    lines = [
        "IESNA:LM-63-2002",
        *keywords,
        "TILT=NONE",
        f"1 -1 1 {len(a)} 1 1 2 0.1 0.1 0.0",
        "1.0 1.0 15",
        " ".join(f"{x:g}" for x in a),
        "0",
        " ".join(f"{x:.6g}" for x in c),
    ]
    return "\r\n".join(lines) + "\r\n"


def load_ies(
    path: str | os.PathLike[str], confine: str | os.PathLike[str] | None = None
) -> Photometry:
    """Read an IES LM-63 file (see `andon.engine.ies.load_ies`); raises IesError."""
    from andon.engine import ies  # the parser imports this module, so import it on use

    return ies.load_ies(path, confine)


def parse_ies(
    data: bytes | str,
    source: str = "<string>",
    base_dir: str | os.PathLike[str] | None = None,
) -> Photometry:
    """Parse IES LM-63 data (see `andon.engine.ies.parse_ies`); raises IesError."""
    from andon.engine import ies

    return ies.parse_ies(data, source, base_dir)
