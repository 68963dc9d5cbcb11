"""IES LM-63 parsing, intensity lookup, flux and GPU tables, on the real files of
shared/data/ies (expectations transcribed from its README.md) and synthetic files with
closed-form answers."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import FrozenInstanceError
from pathlib import Path

import numpy as np
import pytest

from andon.engine.errors import InputError
from andon.engine.ies import load_ies, parse_ies
from andon.engine.photometry import IesError, Photometry, TiltData
from andon.engine.photometry import load_ies as load_ies_from_photometry

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ies"

# From shared/data/ies/README.md: version, type, units type, (n, first, last) vertical,
# (n, first, last) horizontal, symmetry, lamps, lumens per lamp (-1 absolute), multiplier,
# TILT.
README = {
    "echowuzangye_1.IES": (
        "LM-63-2002", "C", 1, (74, 0, 180), (12, 0, 90), "quadrant", 192, -1, 1.032007, "NONE"
    ),
    "echowuzangye_3.IES": (
        "LM-63-2002", "C", 2, (37, 0, 180), (25, 0, 360), "none", 1, -1, 1.0043784, "NONE"
    ),
    "echowuzangye_4.IES": (
        "LM-63-2002", "C", 1, (73, 0, 180), (9, 0, 180), "bilateral", 1, -1, 0.9687, "NONE"
    ),
    "echowuzangye_5.IES": (
        "LM-63-2002", "C", 1, (37, 0, 90), (5, 0, 90), "quadrant", 120, -1, 1.0, "NONE"
    ),
    "echowuzangye_7.IES": (
        "LM-63-2002", "C", 1, (37, 0, 90), (1, 0, 0), "axial", 24, -1, 1.0, "NONE"
    ),
    "echowuzangye_flood_2.2.ies": (
        "LM-63-2002", "B", 2, (45, -90, 90), (45, -90, 90), "none", 1, -1, 1.0, "NONE"
    ),
    "luxcore_ASA_15M_R2.ies": (
        "LM-63-2002", "C", 1, (37, 0, 90), (73, 0, 180), "bilateral", 1, 13000, 1.0, "NONE"
    ),
    "photompy_tilt_include_v19.ies": (
        "LM-63-2019", "C", 2, (5, 0, 90), (3, 0, 90), "quadrant", 1, -1, 1.0, "INCLUDE"
    ),
    "photon-v2_9.IES": (
        "LM-63-1991", "C", 1, (29, 0, 90), (1, 0, 0), "axial", 1, 5000, 1.0, "NONE"
    ),
    "renderpipeline_bollard.ies": (
        "LM-63-2002", "C", 1, (35, 0, 180), (1, 0, 0), "axial", 1, 9000, 1.0, "NONE"
    ),
    "renderpipeline_medium_scatter.ies": (
        "LM-63-2002", "C", 2, (37, 0, 90), (73, 0, 180), "bilateral", 1, 1615, 1.0, "NONE"
    ),
    "renderpipeline_overhead.ies": (
        "LM-63-1995", "C", 1, (19, 0, 90), (5, 0, 90), "quadrant", 8, 5000, 1.0, "NONE"
    ),
    "renderpipeline_vee.ies": (
        "LM-63-1986", "C", 2, (19, 0, 90), (1, 0, 0), "axial", 1, 2350, 2.35, "NONE"
    ),
}  # fmt: skip


@pytest.fixture(scope="module")
def loaded() -> dict[str, Photometry]:
    return {name: load_ies(DATA / name) for name in README}


def _ies(
    vertical: Sequence[float],
    horizontal: Sequence[float],
    rows: Sequence[Sequence[float]],
    *,
    ptype: int = 1,
    version: str | None = "IESNA:LM-63-2002",
    lumens: float = -1,
    multiplier: float = 1.0,
    ballast: str = "1.0 1.0 50",
    tilt: str = "TILT=NONE",
    eol: str = "\n",
) -> str:
    """A synthetic LM-63 file; with the defaults the photometric line is line 4."""
    lines = [version] if version else []
    lines += ["[TEST] synthetic", tilt]
    lines.append(
        f"1 {lumens:g} {multiplier:g} {len(vertical)} {len(horizontal)} {ptype} 2 0.1 0.1 0"
    )
    lines.append(ballast)
    lines.append(" ".join(f"{a:g}" for a in vertical))
    lines.append(" ".join(f"{a:g}" for a in horizontal))
    lines += [" ".join(f"{c:g}" for c in row) for row in rows]
    return eol.join(lines) + eol


def _fibonacci_sphere(n: int) -> np.ndarray:
    """n near-uniform unit vectors (Fibonacci lattice, equal-area in z)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


# ------------------------------------------------------------------ real files


def test_every_file_in_the_data_folder_is_covered() -> None:
    on_disk = {p.name for p in DATA.iterdir() if p.suffix.lower() == ".ies"}
    assert on_disk == set(README)


@pytest.mark.parametrize("name", sorted(README))
def test_real_file_matches_its_readme_row(name: str, loaded: dict[str, Photometry]) -> None:
    version, kind, units, (nv, v0, v1), (nh, h0, h1), sym, lamps, lumens, mult, tilt = README[name]
    p = loaded[name]
    assert p.version == version
    assert p.photometric_type == kind
    assert p.units_type == units
    assert (len(p.vertical_angles_deg), p.vertical_angles_deg[0], p.vertical_angles_deg[-1]) == (
        nv,
        v0,
        v1,
    )
    assert (
        len(p.horizontal_angles_deg),
        p.horizontal_angles_deg[0],
        p.horizontal_angles_deg[-1],
    ) == (nh, h0, h1)
    assert p.candela.shape == (nh, nv)
    assert p.symmetry == sym
    assert p.n_lamps == lamps
    assert p.lumens_per_lamp == lumens
    assert p.is_absolute == (lumens == -1)
    assert p.candela_multiplier == pytest.approx(mult, rel=1e-12)
    assert p.tilt_spec == tilt
    assert (p.tilt is not None) == (tilt == "INCLUDE")
    assert np.all(p.candela >= 0)
    assert p.max_candela == pytest.approx(float(p.candela.max()))


def test_photometry_module_reexports_the_loader() -> None:
    p = load_ies_from_photometry(DATA / "renderpipeline_vee.ies")
    assert p.version == "LM-63-1986"


@pytest.mark.parametrize("name", sorted(README))
def test_flux_matches_an_independent_sphere_quadrature(
    name: str, loaded: dict[str, Photometry]
) -> None:
    """total_lumens (exact integral of the bilinear interpolant, symmetry unfolded) against
    4π·mean(I) over a 200 000-point Fibonacci lattice through intensity_local. Observed
    agreement is ~1e-7; 1e-4 still catches any wrong weight, symmetry factor or fold."""
    p = loaded[name]
    estimate = 4.0 * math.pi * float(np.mean(p.intensity_local(_fibonacci_sphere(200_000))))
    assert estimate == pytest.approx(p.total_lumens, rel=1e-4)


# Lab-reported luminaire lumens: the files' own [_ABSOLUTELUMENS] keyword (integers), and
# for echowuzangye_3 (no keyword) the Photometric Toolbox figure 13359.57 lm listed in
# echowuzangye/CU-calculations-based-on-IES-file ies/ies_summary.md. Their zonal-lumen
# integration differs from ours, hence 0.3 %.
LAB_LUMENS = {
    "echowuzangye_1.IES": 9217.0,
    "echowuzangye_3.IES": 13359.57,
    "echowuzangye_4.IES": 5822.0,
    "echowuzangye_5.IES": 754.0,
    "echowuzangye_7.IES": 532.0,
}


@pytest.mark.parametrize("name", sorted(LAB_LUMENS))
def test_absolute_flux_matches_the_lab_lumens(name: str, loaded: dict[str, Photometry]) -> None:
    p = loaded[name]
    if "_ABSOLUTELUMENS" in p.keywords:
        assert float(p.keywords["_ABSOLUTELUMENS"]) == LAB_LUMENS[name]
    assert p.lamp_lumens is None and p.luminaire_efficiency is None
    assert p.total_lumens == pytest.approx(LAB_LUMENS[name], rel=3e-3)


@pytest.mark.parametrize(
    "name",
    sorted(n for n, row in README.items() if row[7] != -1),
)
def test_relative_flux_is_a_plausible_fraction_of_the_lamp_lumens(
    name: str, loaded: dict[str, Photometry]
) -> None:
    """A luminaire emits no more than its lamps (efficiency ≤ 1) and real luminaires emit
    at least a fifth of it (louvred bollards are the lowest here, ~28 %)."""
    p = loaded[name]
    _, _, _, _, _, _, lamps, lumens, _, _ = README[name]
    assert p.lamp_lumens == lamps * lumens
    assert p.luminaire_efficiency == pytest.approx(p.total_lumens / (lamps * lumens))
    assert 0.2 <= p.total_lumens / (lamps * lumens) <= 1.0


def test_candela_values_carry_the_multiplier(loaded: dict[str, Photometry]) -> None:
    vee = loaded["renderpipeline_vee.ies"]  # "1 2350 2.35 ...", first value 270.9 cd/klm
    assert vee.candela[0, 0] == pytest.approx(270.9 * 2.35, rel=1e-12)
    assert vee.candela_scale == pytest.approx(2.35)
    one = loaded["echowuzangye_1.IES"]  # multiplier 1.032007, first value 389.00
    assert one.candela[0, 0] == pytest.approx(389.0 * 1.032007, rel=1e-12)


@pytest.mark.parametrize("name", sorted(README))
def test_lookup_is_exact_at_the_measured_angles(name: str, loaded: dict[str, Photometry]) -> None:
    p = loaded[name]
    if p.photometric_type != "C":
        return  # type B node directions: test_type_b_axis_conventions_on_the_floodlight
    h, v = np.meshgrid(
        np.radians(p.horizontal_angles_deg), np.radians(p.vertical_angles_deg), indexing="ij"
    )
    np.testing.assert_allclose(p.intensity(v, h), p.candela, rtol=1e-12, atol=1e-9)


def test_feet_are_converted_to_metres(loaded: dict[str, Photometry]) -> None:
    p = loaded["echowuzangye_1.IES"]  # 1.47 1.47 0.2375 feet
    assert p.units == "feet"
    assert (p.width_m, p.length_m, p.height_m) == pytest.approx(
        (1.47 * 0.3048, 1.47 * 0.3048, 0.2375 * 0.3048)
    )
    m = loaded["echowuzangye_3.IES"]  # .21 .16 0 metres
    assert (m.units, m.width_m, m.length_m) == ("metres", 0.21, 0.16)


def test_keywords_continuations_repeats_and_latin1(loaded: dict[str, Photometry]) -> None:
    one = loaded["echowuzangye_1.IES"]
    assert one.keywords["LUMINAIRE"].split("\n") == [
        "FROSTED TRANSLUCENT PLASTIC DIFFUSER, SANDWICHED BETWEEN CAST",
        "METAL HOUSING AND CAST METAL HEAT SINK, DIFFUSER FROSTED SIDE",
        "IN, 4 WHITE CIRCUIT BOARD EACH WITH 48 LEDS, MOLDED PLASTIC",
        "REFLECTOR WITH SPECULAR FINISH.",
    ]
    assert one.keywords["_ABSOLUTELUMENS"] == "9217"
    five = loaded["echowuzangye_5.IES"]
    assert five.keywords["OTHER"].split("\n") == [
        "INPUT ELECTRICAL: 277.0 VOLTS, 9.39 WATTS, 0.0446 AMPS",
        "TEST PROCEDURE: IESNA LM-79-08",
        "TEST DISTANCE = 20.0 FEET",
    ]
    # byte 0xA0 (Latin-1 no-break space) in the [LUMCAT] line of echowuzangye_4
    assert loaded["echowuzangye_4.IES"].keywords["LUMCAT"].startswith("\xa0BAYLED78W+GDBAYLED78FP")
    vee = loaded["renderpipeline_vee.ies"]  # LM-63-1986: free text, no keywords, a "°"
    assert vee.keywords == {}
    assert vee.header_lines[:2] == (
        "ERCO Leuchten GmbH  BY: ERCO/LUM650/8701",
        "73608023+Q100T3/12V/CL 70\xb0.IES",
    )


def test_crlf_lf_and_cr_files_parse_alike() -> None:
    v, h = [0, 45, 90], [0, 90]
    rows = [[100, 50, 0], [80, 40, 0]]
    parsed = [parse_ies(_ies(v, h, rows, eol=e).encode()) for e in ("\r\n", "\n", "\r")]
    for p in parsed[1:]:
        np.testing.assert_array_equal(p.candela, parsed[0].candela)
        assert p.keywords == parsed[0].keywords == {"TEST": "synthetic"}


def test_numbers_may_wrap_across_lines_and_use_commas() -> None:
    text = (
        "IESNA:LM-63-2002\nTILT=NONE\n1 -1 1 3\n2 1 2 0.1 0.1 0\n1.0 1.0\n50\n"
        "0, 45,\n90 0\n90 100 50\n0 80\n40 0\n"
    )
    p = parse_ies(text)
    np.testing.assert_array_equal(p.candela, [[100, 50, 0], [80, 40, 0]])


# ---------------------------------------------------------------- closed forms


@pytest.mark.parametrize(
    ("vertical", "solid_angle"),
    [((0, 180), 4 * math.pi), ((0, 90), 2 * math.pi), ((90, 180), 2 * math.pi)],
)
def test_isotropic_flux_is_intensity_times_solid_angle(
    vertical: tuple[float, float], solid_angle: float
) -> None:
    v = list(np.linspace(*vertical, 7))
    p = parse_ies(_ies(v, [0], [[250.0] * 7]))
    assert p.total_lumens == pytest.approx(250.0 * solid_angle, rel=1e-12)
    h = [0, 30, 60, 90]  # the same with quadrant symmetry and several planes
    q = parse_ies(_ies(v, h, [[250.0] * 7] * 4))
    assert q.total_lumens == pytest.approx(250.0 * solid_angle, rel=1e-12)


def test_multiplier_and_ballast_factor_scale_the_flux() -> None:
    p = parse_ies(_ies([0, 90, 180], [0], [[10, 10, 10]], multiplier=2.5, ballast="0.8 1 10"))
    assert p.candela_scale == pytest.approx(2.0)
    assert p.total_lumens == pytest.approx(4 * math.pi * 20.0, rel=1e-12)


def test_candela_past_the_engine_bound_is_refused() -> None:
    """Each number finite, their product past 1e15 cd (float32 overflow in the engine:
    frames turned NaN): refused naming the multiplier's line, as is an overflow to inf."""
    with pytest.raises(IesError, match=r"reach 1e\+20 cd: expected at most 1e\+15 cd"):
        parse_ies(_ies([0, 90, 180], [0], [[1e10, 1, 1]], multiplier=1e10))
    with pytest.raises(IesError, match=r"reach inf cd"):
        parse_ies(_ies([0, 90, 180], [0], [[1e300, 1, 1]], multiplier=1e300))
    assert parse_ies(_ies([0, 90, 180], [0], [[1e9, 1, 1]])).max_candela == 1e9


def test_cosine_distribution_gives_pi_i0() -> None:
    """I0·cos θ over 0–90° in 1° steps: the piecewise-linear interpolant's flux is within
    h²/12 (relative, h = 1° = 0.0175 rad) of π·I0."""
    v = np.arange(0, 91, 1.0)
    p = parse_ies(_ies(list(v), [0], [list(1000.0 * np.cos(np.radians(v)))]))
    assert p.total_lumens == pytest.approx(math.pi * 1000.0, rel=3e-5)


@pytest.mark.parametrize(
    ("ptype", "horizontal"),
    [(2, [-90, 0, 90]), (2, [0, 45, 90]), (3, [-90, 0, 90]), (3, [0, 90])],
)
def test_type_a_and_b_isotropic_front_hemisphere(ptype: int, horizontal: list[float]) -> None:
    v = [-90, -30, 0, 30, 90]
    p = parse_ies(_ies(v, horizontal, [[40.0] * 5] * len(horizontal), ptype=ptype))
    assert p.total_lumens == pytest.approx(40.0 * 2 * math.pi, rel=1e-12)
    dirs = _fibonacci_sphere(20_000)
    got = p.intensity_local(dirs)
    np.testing.assert_array_equal(got[dirs[:, 2] > 1e-9], 40.0)
    np.testing.assert_array_equal(got[dirs[:, 2] < -1e-9], 0.0)


# ------------------------------------------------------------- symmetry unfolding


def _depends_on_psi(horizontal: Sequence[float], ptype: int = 1) -> Photometry:
    """Constant in θ over 0–180°, value 100 + 2·(horizontal angle in degrees)."""
    v = [0, 90, 180]
    return parse_ies(_ies(v, horizontal, [[100 + 2 * a] * 3 for a in horizontal], ptype=ptype))


def _at(p: Photometry, psi_deg: float, theta_deg: float = 60.0) -> float:
    return float(p.intensity(math.radians(theta_deg), math.radians(psi_deg)))


def test_quadrant_file_mirrors_into_all_four_quadrants() -> None:
    p = _depends_on_psi([0, 45, 90])
    assert _at(p, 80) == pytest.approx(100 + 2 * 80)
    for psi in (100, 260, 280, -80, 440):
        assert _at(p, psi) == pytest.approx(_at(p, 80), abs=1e-9)
    assert _at(p, 190) == pytest.approx(_at(p, 10), abs=1e-9)
    assert _at(p, 180) == pytest.approx(100.0, abs=1e-9)


def test_bilateral_file_mirrors_about_the_0_180_plane() -> None:
    p = _depends_on_psi([0, 60, 120, 180])
    assert _at(p, 160) == pytest.approx(100 + 2 * 160)
    assert _at(p, 200) == pytest.approx(_at(p, 160), abs=1e-9)
    assert _at(p, 350) == pytest.approx(_at(p, 10), abs=1e-9)


def test_bilateral_90_270_file_mirrors_about_the_90_270_plane() -> None:
    p = _depends_on_psi([90, 180, 270])
    assert p.symmetry == "bilateral-90-270"
    assert _at(p, 150) == pytest.approx(100 + 2 * 150)
    assert _at(p, 30) == pytest.approx(_at(p, 150), abs=1e-9)
    assert _at(p, 300) == pytest.approx(_at(p, 240), abs=1e-9)
    assert _at(p, 0) == pytest.approx(_at(p, 180), abs=1e-9)
    assert p.total_lumens == pytest.approx(
        4.0 * math.pi * float(np.mean(p.intensity_local(_fibonacci_sphere(200_000)))), rel=1e-4
    )


def test_full_circle_is_periodic_across_a_gap_before_360() -> None:
    h = list(range(0, 360, 15))  # 0..345, no 360 plane
    p = _depends_on_psi(h)
    assert p.symmetry == "none"
    assert _at(p, 352.5) == pytest.approx((100 + 2 * 345 + 100) / 2)
    assert _at(p, -10) == pytest.approx(_at(p, 350), abs=1e-9)
    assert _at(p, 200) == pytest.approx(100 + 2 * 200)


def test_outside_the_measured_vertical_range_is_dark() -> None:
    down = parse_ies(_ies([0, 45, 90], [0], [[30, 20, 10]]))
    assert float(down.intensity(math.radians(90), 0.0)) == pytest.approx(10.0)
    assert float(down.intensity(math.radians(95), 0.0)) == 0.0
    up = parse_ies(_ies([90, 135, 180], [0], [[10, 20, 30]]))
    assert float(up.intensity(math.radians(80), 1.0)) == 0.0
    assert float(up.intensity(math.pi, 1.0)) == pytest.approx(30.0)


def test_intensity_and_intensity_local_agree(loaded: dict[str, Photometry]) -> None:
    rng = np.random.default_rng(3)
    theta = rng.uniform(0, math.pi, 5000)
    psi = rng.uniform(-7, 7, 5000)
    dirs = np.stack(
        [np.sin(theta) * np.cos(psi), np.sin(theta) * np.sin(psi), np.cos(theta)], axis=-1
    )
    for name in ("echowuzangye_3.IES", "echowuzangye_4.IES", "echowuzangye_flood_2.2.ies"):
        p = loaded[name]
        np.testing.assert_allclose(
            p.intensity(theta, psi), p.intensity_local(dirs * 3.0), rtol=1e-9, atol=1e-9
        )
    p = loaded["echowuzangye_1.IES"]  # θ past π names the direction on the other side
    assert float(p.intensity(-0.3, 0.2)) == pytest.approx(float(p.intensity(0.3, 0.2 + math.pi)))
    out = p.intensity(np.array([[0.1, np.nan]]), 0.0)
    assert out.shape == (1, 2) and np.isnan(out[0, 1]) and np.isfinite(out[0, 0])


def test_type_b_axis_conventions_on_the_floodlight(loaded: dict[str, Photometry]) -> None:
    """Local +z = H 0 V 0, +x = H +90°, +y = V +90°; rows of the table are horizontal
    angles, and H = ±90° are the poles of the horizontal polar axis."""
    p = loaded["echowuzangye_flood_2.2.ies"]
    h, v = list(p.horizontal_angles_deg), list(p.vertical_angles_deg)
    ih0, iv0 = h.index(0), v.index(0)
    assert float(p.intensity_local([0, 0, 1])) == pytest.approx(p.candela[ih0, iv0])
    a = math.radians(29.0)  # a measured horizontal angle, in the horizontal plane
    got = float(p.intensity_local([math.sin(a), 0, math.cos(a)]))
    assert got == pytest.approx(p.candela[h.index(29), iv0])
    got = float(p.intensity_local([-math.sin(a), 0, math.cos(a)]))
    assert got == pytest.approx(p.candela[h.index(-29), iv0])
    b = math.radians(15.0)  # a measured vertical angle, straight up from the axis
    got = float(p.intensity_local([0, math.sin(b), math.cos(b)]))
    assert got == pytest.approx(p.candela[ih0, v.index(15)])
    assert np.ptp(p.candela[0]) == 0.0 and np.ptp(p.candela[-1]) == 0.0  # the file's poles
    assert float(p.intensity_local([-1, 0, 0])) == pytest.approx(p.candela[0, 0])
    assert float(p.intensity_local([1, 0.0, 0])) == pytest.approx(p.candela[-1, 0])
    assert float(p.intensity_local([0.1, 0.2, -0.9])) == 0.0  # behind the floodlight
    # the beam of this floodlight is centred on the photometric axis
    j, i = np.unravel_index(np.argmax(p.candela), p.candela.shape)
    assert abs(h[j]) <= 3 and abs(v[i]) <= 5


# ------------------------------------------------------------------- GPU table


def test_table_samples_intensity_and_reports_its_error(loaded: dict[str, Photometry]) -> None:
    p = loaded["luxcore_ASA_15M_R2.ies"]
    coarse = p.to_table(33, 64)
    assert coarse.values.shape == (64, 33) and coarse.values.dtype == np.float32
    theta = np.linspace(0, math.pi, 33)
    psi = np.arange(64) * 2 * math.pi / 64
    np.testing.assert_allclose(
        coarse.values, p.intensity(theta[None, :], psi[:, None]), rtol=1e-6, atol=1e-3
    )
    fine = p.to_table(361, 720)
    assert 0.0 < fine.max_relative_error < coarse.max_relative_error < 1.0
    # the error is what it says: the table's bilinear reconstruction at a test direction
    t, s = math.radians(47.3), math.radians(101.9)
    ti, sj = t / math.pi * 32, s / (2 * math.pi) * 64
    i, j = int(ti), int(sj)
    ft, fs = ti - i, sj - j
    table = coarse.values.astype(np.float64)
    approx = (1 - fs) * ((1 - ft) * table[j, i] + ft * table[j, i + 1]) + fs * (
        (1 - ft) * table[j + 1, i] + ft * table[j + 1, i + 1]
    )
    assert abs(approx - float(p.intensity(t, s))) <= coarse.max_relative_error * p.max_candela


def test_table_of_a_smooth_axial_file_is_float32_exact() -> None:
    p = parse_ies(_ies([0, 45, 90, 135, 180], [0], [[7.0] * 5]))
    table = p.to_table(19, 8)
    assert np.all(table.values == np.float32(7.0))
    assert table.max_relative_error < 1e-6


# -------------------------------------------------------- versions and factors


def test_ballast_lamp_factor_applies_only_to_1986_and_1991_files() -> None:
    rows = [[100.0, 50.0, 0.0]]
    for version, applied in (
        (None, 0.9),
        ("IESNA:LM-63-1986", 0.9),
        ("IESNA91", 0.9),
        ("IESNA:LM-63-1995", 1.0),
        ("IESNA:LM-63-2002", 1.0),
        ("IES:LM-63-2019", 1.0),
    ):
        p = parse_ies(_ies([0, 45, 90], [0], rows, version=version, ballast="1.0 0.9 10"))
        assert p.version == {None: "LM-63-1986", "IESNA91": "LM-63-1991"}.get(
            version, f"LM-63-{(version or '')[-4:]}"
        )
        assert p.ballast_line_value2 == pytest.approx(0.9)
        assert p.ballast_lamp_factor == pytest.approx(applied)
        assert p.candela[0, 0] == pytest.approx(100.0 * applied)


def test_2019_file_generation_type_is_not_a_factor(loaded: dict[str, Photometry]) -> None:
    p = loaded["photompy_tilt_include_v19.ies"]  # "1.0 1.10000 400", first candela 10000
    assert p.file_generation_type == "1.10000"
    assert p.candela[0, 0] == 10000.0
    assert p.input_watts == 400.0
    assert loaded["echowuzangye_1.IES"].file_generation_type is None


# -------------------------------------------------------------------------- tilt


def test_tilt_include_is_read_and_applied_as_a_mounting_multiplier(
    loaded: dict[str, Photometry],
) -> None:
    p = loaded["photompy_tilt_include_v19.ies"]
    assert p.tilt is not None and p.tilt.geometry == 1
    np.testing.assert_array_equal(p.tilt.angles_deg, [0, 15, 30, 45, 60, 75, 90])
    np.testing.assert_array_equal(p.tilt.factors, [1.0, 0.98, 0.95, 0.90, 0.85, 0.80, 0.75])
    f = p.tilt.factor(np.radians([0.0, 45.0, 80.0, 100.0, 180.0]))
    np.testing.assert_allclose(f, [1.0, 0.90, 0.80 - 0.05 / 3, 0.80 - 0.05 / 3, 1.0])
    # a downlight frame (columns x, y, z = axis down), then tilted 45° about world x
    down = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])
    assert p.tilt_angle(down) == pytest.approx(0.0)
    assert p.tilt_multiplier(down) == pytest.approx(1.0)
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    rot = np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])
    assert p.tilt_angle(rot @ down) == pytest.approx(math.pi / 4)
    assert p.tilt_multiplier(rot @ down) == pytest.approx(0.90)
    assert loaded["echowuzangye_1.IES"].tilt_multiplier(rot @ down) == 1.0


def test_tilt_file_is_resolved_against_the_ies_folder(tmp_path: Path) -> None:
    (tmp_path / "lamps").mkdir()
    (tmp_path / "lamps" / "mh.tlt").write_text("3\r\n3\r\n0 45 90\r\n0.8 0.9 1.0\r\n")
    text = _ies([0, 90], [0], [[10, 5]], tilt="TILT=lamps/mh.tlt")
    (tmp_path / "lum.ies").write_text(text)
    p = load_ies(tmp_path / "lum.ies")
    assert p.tilt_spec == "lamps/mh.tlt"
    assert p.tilt is not None and p.tilt.geometry == 3
    np.testing.assert_array_equal(p.tilt.factors, [0.8, 0.9, 1.0])
    # geometry 3, type C: the lamp lies along local y, horizontal when the luminaire hangs
    down = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0]])
    assert p.tilt_angle(down) == pytest.approx(math.pi / 2)
    assert p.tilt_multiplier(down) == pytest.approx(1.0)
    with pytest.raises(IesError, match="needs the IES file's folder"):
        parse_ies(text, "lum.ies")
    absolute = _ies([0, 90], [0], [[10, 5]], tilt=f"TILT={tmp_path / 'lamps' / 'mh.tlt'}")
    assert parse_ies(absolute, "abs.ies").tilt is not None
    # confined to a bundle's folder (as SceneBundle loads them): inside it reads, a tilt
    # file outside it — absolute or climbing out — is refused, not read
    assert load_ies(tmp_path / "lum.ies", confine=tmp_path).tilt is not None
    (tmp_path / "bundle").mkdir()
    for spec in (f"{tmp_path / 'lamps' / 'mh.tlt'}", "../lamps/mh.tlt"):
        (tmp_path / "bundle" / "lum.ies").write_text(
            _ies([0, 90], [0], [[10, 5]], tilt=f"TILT={spec}")
        )
        with pytest.raises(IesError, match="outside the scene bundle"):
            load_ies(tmp_path / "bundle" / "lum.ies", confine=tmp_path / "bundle")


def test_tilt_data_validation() -> None:
    with pytest.raises(ValueError, match="geometry"):
        TiltData(4, np.array([0.0]), np.array([1.0]))


# --------------------------------------------------------------- malformed files


def _error(text: str | bytes, source: str = "bad.ies") -> IesError:
    with pytest.raises(IesError) as info:
        parse_ies(text, source)
    assert isinstance(info.value, InputError)
    return info.value


GOOD = _ies([0, 45, 90], [0, 90], [[100, 50, 0], [80, 40, 0]])  # photometric line 4


def test_good_synthetic_file_parses() -> None:
    assert parse_ies(GOOD).candela.shape == (2, 3)


def test_empty_file() -> None:
    assert "empty file" in str(_error(b""))
    assert "empty file" in str(_error(b"\r\n  \n"))


def test_missing_tilt_line() -> None:
    err = _error(GOOD.replace("TILT=NONE\n", ""))
    assert "no TILT= line" in err.message and str(err).startswith("bad.ies: ")


def test_missing_tilt_file(tmp_path: Path) -> None:
    (tmp_path / "lum.ies").write_text(GOOD.replace("TILT=NONE", "TILT=lamp.tlt"))
    with pytest.raises(IesError) as info:
        load_ies(tmp_path / "lum.ies")
    assert "TILT file 'lamp.tlt' not found" in info.value.message
    assert info.value.line == 3


def test_truncated_file() -> None:
    err = _error(GOOD.rsplit("80 40 0", 1)[0] + "80 40\n")
    assert str(err).startswith("bad.ies line 9:")
    assert "truncated file: expected 6 candela values" in err.message
    assert "got 5" in err.message


def test_counts_that_do_not_match_the_data() -> None:
    extra = GOOD + "70 30 0\n"
    err = _error(extra)
    assert "3 more numbers after the candela table" in err.message
    assert "angle counts on line 4" in err.message and err.line == 10
    err = _error(GOOD.replace("1 -1 1 3 2 1", "1 -1 1 3 3 1"))  # says 3 horizontal angles
    assert "horizontal angles must be 0 alone" in err.message
    assert "got 0 to 100 (3 angles); line 4 gives 3 vertical and 3 horizontal angles" in str(err)


def test_text_where_a_number_belongs() -> None:
    err = _error(GOOD.replace("100 50 0", "100 5O 0"))
    assert str(err).startswith("bad.ies line 8:")
    assert "expected a number (candela values" in err.message and "'5O'" in err.message
    err = _error(GOOD.replace("1 -1 1 3 2 1 2", "1 -1 one 3 2 1 2"))
    assert "expected a number (candela multiplier), got 'one'" in err.message


def test_decreasing_angles() -> None:
    err = _error(GOOD.replace("0 45 90\n", "0 50 45\n"))
    assert "vertical angles must increase: 45 follows 50" in err.message
    assert err.line == 6


def test_negative_candela() -> None:
    err = _error(GOOD.replace("80 40 0", "80 -5 0"))
    assert "negative candela value -5 at horizontal angle 90 deg, vertical angle 45" in str(err)
    assert err.line == 9


def test_unknown_photometric_type() -> None:
    err = _error(GOOD.replace("1 -1 1 3 2 1 2", "1 -1 1 3 2 4 2"))
    assert "photometric type must be 1 (type C), 2 (type B) or 3 (type A), got 4" in err.message
    assert err.line == 4


def test_illegal_vertical_and_horizontal_ranges() -> None:
    err = _error(_ies([0, 45, 85], [0], [[1, 2, 3]]))
    assert "vertical angles must start at 0 or 90 and end at 90 or 180 degrees, got 0 to 85" in (
        err.message
    )
    err = _error(_ies([0, 90], [0, 60, 120], [[1, 2]] * 3))
    assert "horizontal angles must be 0 alone, 0 to 90, 0 to 180" in err.message
    assert "got 0 to 120" in err.message and err.line == 7
    err = _error(_ies([0, 45, 80], [0, 90], [[1, 2, 3]] * 2, ptype=2))
    assert (
        "type B vertical angles must start at -90 or 0 and end at 90 degrees, got 0 to 80"
        in err.message
    )


def test_photometric_line_with_missing_numbers_is_named() -> None:
    """The real echowuzangye_1.IES with three numbers dropped from its photometric line."""
    data = (DATA / "echowuzangye_1.IES").read_bytes()
    broken = data.replace(
        b"192 -1 1.032007 74 12 1 1 1.47 1.47 0.2375", b"192 -1 1.032007 74 12 1 1"
    )
    err = _error(broken, "echowuzangye_1.IES")
    assert str(err).startswith(
        "echowuzangye_1.IES line 27: expected 10 numbers on the photometric line, got 7"
    )


def test_unknown_version_line() -> None:
    err = _error(GOOD.replace("IESNA:LM-63-2002", "IESNA:LM-63-2031"))
    assert "unknown version line 'IESNA:LM-63-2031'" in err.message and err.line == 1


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(IesError, match="file not found"):
        load_ies(tmp_path / "nope.ies")


def test_photometry_is_frozen(loaded: dict[str, Photometry]) -> None:
    p = loaded["echowuzangye_7.IES"]
    with pytest.raises(FrozenInstanceError):
        p.version = "x"  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        p.candela[0, 0] = 1.0
    with pytest.raises(TypeError):
        p.keywords["X"] = "y"  # type: ignore[index]
