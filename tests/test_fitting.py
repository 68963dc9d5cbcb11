"""Fitting illuminance–RGB models from lux/code measurements synthesised from real DoRF curves."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from andon.engine.errors import InputError
from andon.engine.fitting import (
    FitOptions,
    Measurement,
    fit_channel,
    fit_linear,
    fit_measurements,
    fit_power,
    fit_table,
    isotonic_regression,
    read_measurements_csv,
)
from andon.engine.response import RgbResponse, TableResponse

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DORF_B = DATA / "camera-response" / "dorf_B.txt"
GRID = np.arange(1024) / 1023  # DoRF irradiance grid

# DoRF rows (0-based, README): 163 is B = I (a linear camera), 160 B = I**0.4 (gamma),
# 0 agfacolor-futura-100 red, 58 agfa-scala-200x, 62 agfa-scala-200x pull, 112
# Ektachrome-100-plus red: film curves far from any power law (best power fit 3.5–25 codes RMS).
LINEAR_CAMERA, GAMMA_CAMERA = 163, 160
FILM_CURVES = (0, 58, 62, 112)

ALBEDO, E_REF = 0.8, 1000.0  # I = ALBEDO·E/E_REF: saturation at 1250 lux
LEVELS = np.geomspace(5.0, 1400.0, 24)  # lux; the top level saturates
# lux levels never measured: geometric midpoints, below saturation
HELD_OUT = np.sqrt(LEVELS[:-1] * LEVELS[1:])
HELD_OUT = HELD_OUT[ALBEDO * HELD_OUT / E_REF < 1.0]


@pytest.fixture(scope="module")
def dorf() -> np.ndarray:
    curves = np.loadtxt(DORF_B)
    assert curves.shape == (201, 1024)
    return curves


def truth(curve: np.ndarray, lux: np.ndarray) -> np.ndarray:
    """Noise-free code of a surface of albedo ALBEDO under lux, camera response `curve`."""
    return 255.0 * np.interp(ALBEDO * np.asarray(lux) / E_REF, GRID, curve)


def synthesize(
    curve: np.ndarray, lux: np.ndarray, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """8-bit codes: truth + Gaussian noise, rounded and clipped; a sensor past full scale
    (I ≥ 1) reads 255 whatever the noise."""
    code = np.clip(np.round(truth(curve, lux) + rng.normal(0.0, sigma, lux.shape)), 0, 255)
    code[ALBEDO * lux / E_REF >= 1.0] = 255.0
    return code


def measured(curve: np.ndarray, seed: int, sigma: float = 1.0, repeats: int = 2):
    lux = np.repeat(LEVELS, repeats)
    return lux, synthesize(curve, lux, sigma, np.random.default_rng(seed))


# --- kind selection on real curves ---------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_linear_camera_selects_linear(dorf: np.ndarray, seed: int) -> None:
    lux, code = measured(dorf[LINEAR_CAMERA], seed)
    fit = fit_channel(lux, code)
    assert fit.kind == "linear"
    assert fit.model.gain == pytest.approx(255 * ALBEDO / E_REF, rel=0.01)
    assert fit.model.offset == pytest.approx(0.0, abs=0.5)
    # the top level saturates; at 5 lux (code ≈ 1) noise can clip some blacks
    assert fit.n_saturated == int(np.sum(code >= 254.5)) == 2
    assert fit.n_black == int(np.sum(code <= 0.5))
    assert fit.n_samples == 48 - fit.n_saturated - fit.n_black
    assert fit.reason.startswith(f"linear: held-out RMS {fit.heldout_rms:.2f} ≤ tolerance")
    # noise σ = 1 plus rounding: held-out RMS near 1.04
    assert 0.8 < fit.heldout_rms < 1.3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gamma_camera_selects_power(dorf: np.ndarray, seed: int) -> None:
    lux, code = measured(dorf[GAMMA_CAMERA], seed)
    fit = fit_channel(lux, code)
    assert fit.kind == "power"
    assert fit.model.exponent == pytest.approx(0.4, abs=0.02)
    assert fit.candidates["linear"] > 10.0 * fit.candidates["power"]
    assert "linear" in fit.reason and "> tolerance" in fit.reason


@pytest.mark.parametrize("index", FILM_CURVES)
def test_non_power_film_curve_selects_table(dorf: np.ndarray, index: int) -> None:
    lux, code = measured(dorf[index], seed=index)
    fit = fit_channel(lux, code)
    assert fit.kind == "table"
    assert fit.candidates["power"] > 2.0 * fit.candidates["table"]
    assert fit.candidates["linear"] > 2.0 * fit.candidates["table"]


@pytest.mark.parametrize(
    ("index", "rms_tol", "max_tol"),
    [(LINEAR_CAMERA, 0.6, 1.5), (GAMMA_CAMERA, 0.6, 1.5)] + [(i, 2.0, 5.0) for i in FILM_CURVES],
)
def test_fit_recovers_curve_on_held_out_lux_levels(
    dorf: np.ndarray, index: int, rms_tol: float, max_tol: float
) -> None:
    # σ = 1 code noise, 24 levels × 2; error against the noise-free curve at lux levels that
    # were never measured. Parametric kinds average the noise away; a table interpolates
    # between levels, so it keeps some noise and the curve's bends between knots.
    for seed in (10, 11):
        lux, code = measured(dorf[index], seed)
        fit = fit_channel(lux, code)
        err = fit.model.forward(HELD_OUT) - truth(dorf[index], HELD_OUT)
        assert math.sqrt(np.mean(err**2)) <= rms_tol
        assert np.max(np.abs(err)) <= max_tol


# --- hard cases (DESIGN §4) ----------------------------------------------------------------


def test_saturation_is_excluded_and_fit_stays_good(dorf: np.ndarray) -> None:
    # a third of the levels past saturation
    lux = np.repeat(np.geomspace(20.0, 3000.0, 30), 2)
    code = synthesize(dorf[GAMMA_CAMERA], lux, 1.0, np.random.default_rng(3))
    n_saturated = int(np.sum(code >= 254.5))
    assert n_saturated == 12
    fit = fit_channel(lux, code)
    assert fit.n_saturated == n_saturated
    assert fit.n_samples == lux.size - n_saturated
    assert fit.kind == "power"
    held = HELD_OUT[HELD_OUT > 20.0]
    err = fit.model.forward(held) - truth(dorf[GAMMA_CAMERA], held)
    assert np.max(np.abs(err)) < 1.0
    np.testing.assert_array_equal(fit.model.forward([1300.0, 3000.0, 1e7]), 255.0)


def test_clipped_blacks_are_excluded() -> None:
    # a camera with a dead zone: code = 0.3·(E − 40), clipped at 0 below 40 lux
    lux = np.linspace(0.0, 500.0, 26)
    code = np.clip(np.round(0.3 * (lux - 40.0) * 4) / 4, 0, 255)
    fit = fit_channel(lux, code)
    assert fit.n_black == int(np.sum(code <= 0.5)) == 3
    # what is left is exactly linear: c = −12 + 0.3·E; offset ≥ 0 forces the best line through
    # the origin, which loses to the table
    assert fit.kind == "table"
    np.testing.assert_allclose(fit.model.forward([100.0, 300.0]), [18.0, 78.0], atol=0.2)


def test_noisy_non_monotone_data_gives_monotone_fits() -> None:
    rng = np.random.default_rng(5)
    lux = np.linspace(10.0, 400.0, 40)
    code = np.clip(30.0 + 0.1 * lux + rng.normal(0.0, 4.0, lux.size), 0, 255)
    assert np.sum(np.diff(code) < 0) >= 10  # the data really go up and down
    dense = np.linspace(0.0, 2000.0, 20001)
    for model in (fit_linear(lux, code), fit_power(lux, code), fit_table(lux, code)):
        assert model is not None
        assert np.all(np.diff(model.forward(dense)) >= 0.0)
    table = fit_table(lux, code)
    assert isinstance(table, TableResponse)
    assert all(b >= a for a, b in zip(table.code, table.code[1:], strict=False))
    fit = fit_channel(lux, code)
    # the truth is a line; with σ = 4 the tolerance is 1.1 × best, and linear is within it
    assert fit.kind == "linear"
    assert fit.model.gain == pytest.approx(0.1, rel=0.15)


def test_flat_segment_is_fitted_flat() -> None:
    # a response with a plateau at 120 between 200 and 400 lux, measured with σ = 0.5
    knots = TableResponse(lux=[0, 200, 400, 800], code=[10, 120, 120, 240])
    lux = np.repeat(np.linspace(20.0, 780.0, 39), 2)
    code = knots.forward(lux) + np.random.default_rng(6).normal(0.0, 0.5, lux.size)
    fit = fit_channel(lux, code)
    assert fit.kind == "table"
    plateau = np.linspace(220.0, 380.0, 50)
    np.testing.assert_allclose(fit.model.forward(plateau), 120.0, atol=0.6)
    # the inverse of a code on the plateau lands inside it
    assert 200.0 <= float(fit.model.inverse(120.0)) <= 400.0
    assert fit.heldout_rms < 0.2 * min(fit.candidates["linear"], fit.candidates["power"])


def test_exactly_flat_measurements_keep_the_flat_run() -> None:
    lux = [100.0, 200.0, 300.0, 400.0, 500.0]
    code = [40.0, 80.0, 80.0, 80.0, 120.0]
    table = fit_table(lux, code)
    assert table is not None
    assert table.lux == [100.0, 200.0, 400.0, 500.0]
    assert table.code == [40.0, 80.0, 80.0, 120.0]
    assert float(table.inverse(80.0)) == 300.0  # midpoint of the flat run


def test_two_lux_values_take_the_line_through_them() -> None:
    fit = fit_channel([100.0, 200.0], [50.0, 90.0], material="wood", channel="g")
    assert fit.kind == "linear"
    assert fit.model.gain == pytest.approx(0.4, rel=1e-12)
    assert fit.model.offset == pytest.approx(10.0, rel=1e-12)
    assert fit.heldout_rms is None and fit.heldout_max is None
    assert fit.candidates == {"linear": None, "power": None, "table": None}
    assert "only 2 distinct lux values" in fit.reason


def test_three_lux_values_cross_validate_without_power() -> None:
    fit = fit_channel([100.0, 200.0, 300.0], [50.0, 90.0, 130.0])
    assert fit.candidates["power"] is None  # 2 training levels cannot fix 3 parameters
    assert fit.candidates["linear"] == pytest.approx(0.0, abs=1e-9)
    assert fit.candidates["table"] == pytest.approx(0.0, abs=1e-9)
    assert fit.kind == "linear"
    assert fit.n_levels == 3


def test_duplicate_lux_values_are_held_out_together() -> None:
    rng = np.random.default_rng(8)
    lux = np.linspace(10.0, 500.0, 12)
    code = 5.0 + 20.0 * lux**0.3 + rng.normal(0.0, 1.0, lux.size)
    once = fit_channel(lux, code)
    twice = fit_channel(np.tile(lux, 2), np.tile(code, 2))
    # exact copies add no information: if copies leaked across folds the table would score
    # near 0 on them
    for kind, rms in once.candidates.items():
        assert twice.candidates[kind] == pytest.approx(rms, rel=1e-9)
    assert twice.kind == once.kind
    assert twice.n_samples == 24 and twice.n_levels == 12


def test_duplicates_are_averaged_in_the_table() -> None:
    table = fit_table([100.0, 100.0, 200.0, 200.0, 200.0], [40.0, 44.0, 80.0, 81.0, 85.0])
    assert table is not None
    assert table.lux == [100.0, 200.0]
    assert table.code == pytest.approx([42.0, 82.0])


def test_illuminance_over_the_fitted_range(dorf: np.ndarray) -> None:
    for index in (LINEAR_CAMERA, GAMMA_CAMERA, 58):
        lux, code = measured(dorf[index], seed=4)
        model = fit_channel(lux, code).model
        far = np.array([1400.0, 1e4, 1e9, 1e300, math.inf])
        c = model.forward(far)
        assert np.all(np.isfinite(c)) and np.all((c >= 0) & (c <= 255))
        assert np.all(np.diff(c) >= 0)
        # and below the lowest measured level down to 0 lux
        near = np.array([0.0, 1e-9, 1.0, 5.0])
        c = model.forward(near)
        assert np.all(np.isfinite(c)) and np.all((c >= 0) & (c <= 255))
        assert np.all(np.diff(c) >= 0)


def test_fitted_luts_bound_their_errors(dorf: np.ndarray) -> None:
    lux = np.repeat(LEVELS, 2)
    rng = np.random.default_rng(9)
    fits = [fit_channel(lux, synthesize(dorf[i], lux, 1.0, rng)) for i in (LINEAR_CAMERA, 160, 58)]
    rgb = RgbResponse(r=fits[0].model, g=fits[1].model, b=fits[2].model)
    assert [f.kind for f in fits] == ["linear", "power", "table"]
    e = np.random.default_rng(1).uniform(0.0, 2000.0, 200_000)
    for model, lut in zip(rgb.channels, rgb.to_luts(512), strict=True):
        assert np.max(np.abs(lut.lookup_forward(e) - model.forward(e))) <= (
            lut.forward_max_error + 1e-9
        )
        c = np.random.default_rng(2).uniform(model.black_level, model.max_code, 200_000)
        rt = np.max(np.abs(model.forward(lut.lookup_inverse(c)) - c))
        assert rt <= lut.roundtrip_max_error + 1e-9 <= 255.0 / 511 + 1e-9


# --- errors -----------------------------------------------------------------------------------


def test_too_few_levels_after_exclusion_name_material_and_channel() -> None:
    with pytest.raises(InputError) as info:
        fit_channel(
            [10.0, 20.0, 30.0, 30.0], [0.0, 255.0, 255.0, 120.0], material="wood", channel="b"
        )
    message = str(info.value)
    assert message.startswith("material 'wood' channel b:")
    assert "after excluding 2 saturated (code ≥ 254.5) and 1 black" in message
    assert message.endswith("got 1")


def test_codes_that_do_not_rise_are_rejected() -> None:
    with pytest.raises(InputError, match=r"material 'm' channel r: the codes do not rise"):
        fit_channel([10.0, 20.0, 30.0, 40.0], [90.0, 70.0, 50.0, 30.0], material="m", channel="r")


@pytest.mark.parametrize(
    ("lux", "code", "expected"),
    [
        ([1.0, math.nan], [1.0, 2.0], "lux[1]: expected a finite number, got nan"),
        ([1.0, -2.0], [1.0, 2.0], "lux[1]: expected an illuminance ≥ 0, got -2.0"),
        ([1.0, 2.0], [1.0, 256.0], "code[1]: expected a code value in [0, 255], got 256.0"),
        (
            [1.0, 2.0],
            [1.0],
            "expected lux and code as 1-D arrays of equal length, got shapes (2,) and (1,)",
        ),
    ],
)
def test_bad_samples_are_rejected(lux: list[float], code: list[float], expected: str) -> None:
    with pytest.raises(InputError) as info:
        fit_channel(lux, code, material="m", channel="g")
    assert str(info.value) == f"material 'm' channel g: {expected}"


@pytest.mark.parametrize(
    ("kwargs", "where"),
    [
        ({"tolerance_abs": -1.0}, "tolerance_abs"),
        ({"tolerance_rel": math.nan}, "tolerance_rel"),
        ({"black_code": 200.0, "saturated_code": 100.0}, "black_code, saturated_code"),
        ({"folds": 1}, "folds"),
    ],
)
def test_fit_options_are_validated(kwargs: dict[str, float], where: str) -> None:
    with pytest.raises(InputError) as info:
        FitOptions(**kwargs)  # type: ignore[arg-type]
    assert info.value.where == where


def test_tolerance_decides_between_kinds(dorf: np.ndarray) -> None:
    lux, code = measured(dorf[GAMMA_CAMERA], seed=0)
    strict = fit_channel(lux, code)
    loose = fit_channel(lux, code, FitOptions(tolerance_abs=100.0))
    assert strict.kind == "power"
    assert loose.kind == "linear"
    assert loose.reason.startswith(
        f"linear: held-out RMS {loose.candidates['linear']:.2f} ≤ tolerance 100.00"
    )


# --- pool adjacent violators -------------------------------------------------------------------


def test_isotonic_regression_known_values() -> None:
    np.testing.assert_allclose(isotonic_regression([1, 3, 2, 4]), [1, 2.5, 2.5, 4])
    np.testing.assert_allclose(isotonic_regression([5, 4, 3, 2, 1]), [3] * 5)
    np.testing.assert_allclose(isotonic_regression([1, 2, 2, 3]), [1, 2, 2, 3])
    # weights: (3·3 + 1·1)/4 = 2.5
    np.testing.assert_allclose(isotonic_regression([3, 1], [3, 1]), [2.5, 2.5])


def test_isotonic_regression_is_the_least_squares_projection() -> None:
    rng = np.random.default_rng(11)
    y = np.cumsum(rng.normal(0.1, 1.0, 60))
    fit = isotonic_regression(y)
    assert np.all(np.diff(fit) >= 0)
    # no monotone perturbation of the fit lowers the squared error (first-order optimality:
    # for every prefix the residual sum is ≥ 0; it is 0 at block ends)
    prefix = np.cumsum(y - fit)
    assert np.all(prefix >= -1e-9)
    assert abs(prefix[-1]) < 1e-9


# --- measurement sets and CSV ------------------------------------------------------------------


def test_fit_measurements_groups_materials(dorf: np.ndarray) -> None:
    rng = np.random.default_rng(12)
    lux = np.repeat(LEVELS, 2)
    rows = []
    for name, index in (("plaster", LINEAR_CAMERA), ("wood", GAMMA_CAMERA)):
        codes = [synthesize(dorf[index], lux, 1.0, rng) * s for s in (1.0, 0.9, 0.8)]
        rows += [
            Measurement(name, float(e), *(float(c[i]) for c in codes)) for i, e in enumerate(lux)
        ]
    fits = fit_measurements(rows)
    assert list(fits) == ["plaster", "wood"]
    assert [fits["plaster"].r.kind, fits["wood"].r.kind] == ["linear", "power"]
    rgb = fits["wood"].response()
    assert isinstance(rgb, RgbResponse)
    assert RgbResponse.model_validate_json(rgb.model_dump_json()) == rgb
    doc = fits["plaster"].to_dict()
    assert set(doc) == {"r", "g", "b"}
    assert doc["g"]["parameters"]["kind"] == "linear"
    assert doc["g"]["excluded"] == {"saturated": fits["plaster"].g.n_saturated, "black": 0}


def test_fit_measurements_rejects_an_empty_set() -> None:
    with pytest.raises(InputError, match="expected at least one measurement"):
        fit_measurements([])


def test_read_csv_tolerates_whitespace_bom_and_blank_lines(tmp_path: Path) -> None:
    path = tmp_path / "m.csv"
    path.write_text(
        "\ufeff material , lux ,r, g ,b\n\nwood, 100, 10, 20, 30\n  tile ,0,0,0.5,255\n",
        encoding="utf-8",
    )
    assert read_measurements_csv(path) == [
        Measurement("wood", 100.0, 10.0, 20.0, 30.0),
        Measurement("tile", 0.0, 0.0, 0.5, 255.0),
    ]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("wood,100,1,2,3\n", "line 1: expected the header 'material,lux,r,g,b', got 'wood,100"),
        ("material,lux,r,g\n", "line 1: expected the header 'material,lux,r,g,b', got"),
        ("material,lux,r,g,b\nwood,1,2,3\n", "line 2: expected 5 columns"),
        ("material,lux,r,g,b\nw,1,2,3,4\nw,x,2,3,4\n", "line 3: column 'lux': expected a number"),
        ("material,lux,r,g,b\nw,1,2,nan,4\n", "line 2: column 'g': expected a finite number"),
        ("material,lux,r,g,b\nw,inf,2,3,4\n", "line 2: column 'lux': expected a finite number"),
        ("material,lux,r,g,b\nw,-1,2,3,4\n", "line 2: column 'lux': expected an illuminance ≥ 0"),
        ("material,lux,r,g,b\n\nw,1,2,3,256\n", "line 3: column 'b': expected a code value in"),
        ("material,lux,r,g,b\nw,1,-0.5,3,4\n", "line 2: column 'r': expected a code value in"),
        ("material,lux,r,g,b\n,1,2,3,4\n", "line 2: column 'material': expected a name"),
        ("material,lux,r,g,b\n", "expected at least one measurement after the header"),
        ("", "expected the header 'material,lux,r,g,b', got an empty file"),
    ],
)
def test_read_csv_errors_name_line_and_column(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputError) as info:
        read_measurements_csv(path)
    assert expected in str(info.value)
    assert str(info.value).startswith(str(path))


def test_read_csv_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read the file"):
        read_measurements_csv(tmp_path / "absent.csv")


def test_fit_measurements_rejects_bad_rows() -> None:
    with pytest.raises(InputError, match=r"row 1: expected \(material, lux, r, g, b\)"):
        fit_measurements([("a", 1, 2, 3, 4), ("a", 1, 2, 3)])
    with pytest.raises(InputError, match="row 0: expected numbers for lux, r, g, b"):
        fit_measurements([("a", "bright", 2, 3, 4)])
