"""Illuminance–RGB models: closed forms, edge rules, validation, JSON, and the GPU tables."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import TypeAdapter, ValidationError

from andon.engine.errors import InputError
from andon.engine.response import (
    LinearResponse,
    PowerResponse,
    ResponseModel,
    RgbResponse,
    TableResponse,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DORF_B = DATA / "camera-response" / "dorf_B.txt"

LINEAR = LinearResponse(gain=0.5, offset=10.0)
POWER = PowerResponse(scale=20.0, exponent=0.4, offset=5.0)
# a flat run from 100 to 200 lux at code 100, rising again after it
TABLE = TableResponse(lux=[10, 50, 100, 200, 300, 500], code=[20, 60, 100, 100, 150, 200])
# first segment reaches 0 before E = 0 (a dead zone), last knot already at 255
TABLE_DEAD_ZONE = TableResponse(lux=[10, 50, 100], code=[1, 60, 255])
# flat top below 255: the last segment has slope 0
TABLE_FLAT_TOP = TableResponse(lux=[0, 100, 200, 400], code=[5, 150, 200, 200])
MODELS = [LINEAR, POWER, TABLE, TABLE_DEAD_ZONE, TABLE_FLAT_TOP]
IDS = ["linear", "power", "table", "table-dead-zone", "table-flat-top"]


@pytest.fixture(scope="module")
def dorf() -> np.ndarray:
    curves = np.loadtxt(DORF_B)
    assert curves.shape == (201, 1024)
    return curves


def dorf_table(curves: np.ndarray, index: int, lux_max: float = 1000.0) -> TableResponse:
    """DoRF curve `index` as a table: irradiance grid i/1023 scaled to lux_max, codes 255·B."""
    lux = np.arange(1024) / 1023 * lux_max
    return TableResponse(lux=lux.tolist(), code=(255.0 * curves[index]).tolist())


# --- closed forms -------------------------------------------------------------------------


def test_linear_forward_and_inverse_closed_form() -> None:
    e = np.array([0.0, 1.0, 100.0, 489.0, 490.0, 1000.0])
    np.testing.assert_allclose(LINEAR.forward(e), [10.0, 10.5, 60.0, 254.5, 255.0, 255.0])
    assert LINEAR.saturation_lux == 490.0
    np.testing.assert_allclose(LINEAR.inverse([10.0, 60.0, 254.5]), [0.0, 100.0, 489.0])


def test_power_forward_and_inverse_closed_form() -> None:
    e = np.array([0.0, 1.0, 32.0, 243.0])
    expected = 5.0 + 20.0 * e**0.4  # 32**0.4 = 4, 243**0.4 = 9
    np.testing.assert_allclose(POWER.forward(e), expected, rtol=1e-12)
    np.testing.assert_allclose(POWER.forward([32.0, 243.0]), [85.0, 185.0], rtol=1e-12)
    np.testing.assert_allclose(POWER.inverse([85.0, 185.0]), [32.0, 243.0], rtol=1e-12)
    assert POWER.saturation_lux == pytest.approx((250.0 / 20.0) ** 2.5, rel=1e-12)


def test_table_interpolates_and_extrapolates_as_documented() -> None:
    # below the first knot: the first segment (slope 1 code/lux) extended to E = 0
    np.testing.assert_allclose(TABLE.forward([0.0, 5.0, 10.0, 30.0]), [10.0, 15.0, 20.0, 40.0])
    # flat run and beyond the last knot: last slope 0.25 code/lux up to 255 at 720 lux
    np.testing.assert_allclose(
        TABLE.forward([150.0, 250.0, 600.0, 720.0, 800.0]), [100.0, 125.0, 225.0, 255.0, 255.0]
    )
    assert TABLE.saturation_lux == pytest.approx(720.0)
    assert TABLE.black_level == 10.0
    # dead zone: the first segment (59/40 code/lux) reaches 0 at 10 − 40/59 lux
    e0 = 10.0 - 40.0 / 59.0
    np.testing.assert_allclose(
        TABLE_DEAD_ZONE.forward([0.0, e0, 10.0]), [0.0, 0.0, 1.0], atol=1e-12
    )
    assert TABLE_DEAD_ZONE.saturation_lux == 100.0
    # flat top: f stays at 200, which it first reaches at 200 lux
    np.testing.assert_allclose(TABLE_FLAT_TOP.forward([200.0, 300.0, 1e6]), [200.0] * 3)
    assert TABLE_FLAT_TOP.saturation_lux == 200.0
    assert TABLE_FLAT_TOP.max_code == 200.0


def test_table_knots_include_extrapolations() -> None:
    x, y = TABLE.knots()
    np.testing.assert_allclose(x, [0, 10, 50, 100, 200, 300, 500, 720])
    np.testing.assert_allclose(y, [10, 20, 60, 100, 100, 150, 200, 255])


# --- hard cases: extreme inputs, saturated and black codes, flat runs ------------------------


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_forward_is_finite_and_in_range_for_extreme_illuminance(model: ResponseModel) -> None:
    e = np.array([-math.inf, -1e300, -1.0, 0.0, 1e-300, 1e-6, 1.0, 1e6, 1e300, math.inf, math.nan])
    c = model.forward(e)
    assert c.dtype == np.float64
    assert np.all(np.isfinite(c))
    assert np.all((c >= 0.0) & (c <= 255.0))
    # negative and NaN illuminance count as no light
    np.testing.assert_array_equal(c[[0, 1, 2, 10]], model.forward(0.0))
    # far beyond the fitted range the code is the model's maximum
    np.testing.assert_array_equal(c[[8, 9]], model.max_code)


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_forward_is_monotone(model: ResponseModel) -> None:
    e = np.concatenate([[0.0], np.geomspace(1e-6, 10 * model.saturation_lux, 20001)])
    assert np.all(np.diff(model.forward(e)) >= 0.0)


@pytest.mark.parametrize("model", MODELS, ids=IDS)
def test_inverse_of_saturated_and_black_codes(model: ResponseModel) -> None:
    sat = model.saturation_lux
    e = model.inverse([255.0, 300.0, math.inf, 0.0, -5.0, math.nan, model.black_level])
    np.testing.assert_array_equal(e, [sat, sat, sat, 0.0, 0.0, 0.0, 0.0])
    # the inverse of a saturated code is the *smallest* illuminance that saturates
    assert model.forward(sat) == model.max_code
    assert model.forward(sat * (1 - 1e-9)) < model.max_code


@pytest.mark.parametrize("model", [LINEAR, POWER, TABLE_DEAD_ZONE], ids=IDS[:2] + IDS[3:4])
def test_roundtrip_where_strictly_increasing(model: ResponseModel) -> None:
    c = np.linspace(model.black_level, 255.0, 5001)
    np.testing.assert_allclose(model.forward(model.inverse(c)), c, atol=1e-9)
    e = np.geomspace(1e-3, model.saturation_lux, 5001)
    e = e[model.forward(e) > 0.0]  # the dead zone is not invertible
    np.testing.assert_allclose(model.inverse(model.forward(e)), e, rtol=1e-9)


def test_flat_run_inverse_is_midpoint_and_roundtrip_still_holds() -> None:
    # TABLE is flat at 100 over [100, 200] lux
    assert TABLE.inverse(100.0) == 150.0
    # just below it the segment 50…100 lux (0.8 code/lux), just above 200…300 lux (0.5)
    assert TABLE.inverse(100.0 - 1e-6) == pytest.approx(100.0 - 1e-6 / 0.8, rel=1e-12)
    assert TABLE.inverse(100.0 + 1e-6) == pytest.approx(200.0 + 1e-6 / 0.5, rel=1e-12)
    # f(f⁻¹(c)) = clip(c, black, max) for every code, flat runs included
    c = np.linspace(0.0, 255.0, 2551)
    for model in (TABLE, TABLE_FLAT_TOP):
        expected = np.clip(c, model.black_level, model.max_code)
        np.testing.assert_allclose(model.forward(model.inverse(c)), expected, atol=1e-9)


def test_real_dorf_curve_with_flat_run(dorf: np.ndarray) -> None:
    # DoRF curve 118 (Ektachrome-400X red) is flat over grid steps 827…868
    table = dorf_table(dorf, 118)
    lux = np.arange(1024) / 1023 * 1000.0
    plateau = 255.0 * dorf[118, 827]
    assert table.inverse(plateau) == pytest.approx(0.5 * (lux[827] + lux[868]), rel=1e-12)
    c = np.linspace(0.0, 255.0, 4001)
    np.testing.assert_allclose(table.forward(table.inverse(c)), c, atol=1e-9)


# --- validation ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cls", "kwargs", "field", "bad"),
    [
        (LinearResponse, {"gain": math.nan, "offset": 0.0}, "gain", "nan"),
        (LinearResponse, {"gain": math.inf, "offset": 0.0}, "gain", "inf"),
        (LinearResponse, {"gain": 0.0, "offset": 0.0}, "gain", "0.0"),
        (LinearResponse, {"gain": 1.0, "offset": -1.0}, "offset", "-1.0"),
        (LinearResponse, {"gain": 1.0, "offset": 255.0}, "offset", "255.0"),
        (PowerResponse, {"scale": 1.0, "exponent": math.nan}, "exponent", "nan"),
        (PowerResponse, {"scale": -math.inf, "exponent": 1.0}, "scale", "-inf"),
        (PowerResponse, {"scale": 1.0, "exponent": 1.0, "offset": math.nan}, "offset", "nan"),
        (TableResponse, {"lux": [0, math.nan], "code": [0, 1]}, "lux[1]", "nan"),
        (TableResponse, {"lux": [0, 1], "code": [0, math.inf]}, "code[1]", "inf"),
        (TableResponse, {"lux": [-1, 1], "code": [0, 1]}, "lux[0]", "-1.0"),
        (TableResponse, {"lux": [0, 2, 2], "code": [0, 1, 2]}, "lux[2]", "2.0"),
        (TableResponse, {"lux": [0, 1, 2], "code": [0, 5, 4]}, "code[2]", "4.0"),
        (TableResponse, {"lux": [0, 1], "code": [0, 256]}, "code[1]", "256.0"),
        (TableResponse, {"lux": [0], "code": [0]}, "lux", "1"),
    ],
)
def test_bad_parameters_are_rejected_with_field_and_value(
    cls: type, kwargs: dict[str, object], field: str, bad: str
) -> None:
    with pytest.raises(ValidationError) as info:
        cls(**kwargs)
    message = str(info.value)
    assert f"{field}: expected" in message
    assert f"got {bad}" in message


def test_table_rejects_mismatch_and_no_rise() -> None:
    with pytest.raises(ValidationError, match="same number of knots, got 3 and 2"):
        TableResponse(lux=[0, 1, 2], code=[0, 1])
    with pytest.raises(ValidationError, match="last code to exceed the first"):
        TableResponse(lux=[0, 1, 2], code=[7, 7, 7])


def test_saturation_must_be_finite() -> None:
    with pytest.raises(ValidationError, match="saturation illuminance of inf"):
        PowerResponse(scale=1e-30, exponent=0.01)


def test_extra_fields_are_forbidden_and_models_frozen() -> None:
    with pytest.raises(ValidationError, match="gamma"):
        LinearResponse(gain=1.0, gamma=2.2)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="frozen"):
        setattr(LINEAR, "gain", 2.0)  # noqa: B010 (assignment must fail)


def test_json_roundtrip_and_discriminator() -> None:
    rgb = RgbResponse(r=LINEAR, g=POWER, b=TABLE)
    text = rgb.model_dump_json()
    doc = json.loads(text)
    assert doc["r"] == {"kind": "linear", "gain": 0.5, "offset": 10.0}
    assert doc["b"]["kind"] == "table"
    again = RgbResponse.model_validate_json(text)
    assert again == rgb
    assert isinstance(again.g, PowerResponse)
    adapter: TypeAdapter[ResponseModel] = TypeAdapter(ResponseModel)
    assert isinstance(
        adapter.validate_python({"kind": "power", "scale": 1, "exponent": 2}), PowerResponse
    )
    with pytest.raises(ValidationError, match="union_tag_invalid"):
        adapter.validate_python({"kind": "spline", "gain": 1})
    schema = RgbResponse.model_json_schema()
    assert set(schema["properties"]) == {"r", "g", "b"}


def test_rgb_forward_and_inverse_per_channel() -> None:
    rgb = RgbResponse(r=LINEAR, g=POWER, b=TABLE)
    e = np.array([[[100.0, 32.0, 30.0], [0.0, 243.0, 1e9]]])  # (1, 2, 3)
    c = rgb.forward(e)
    assert c.shape == (1, 2, 3)
    np.testing.assert_allclose(c, [[[60.0, 85.0, 40.0], [10.0, 185.0, 255.0]]], rtol=1e-12)
    np.testing.assert_allclose(rgb.inverse(c)[0, 0], [100.0, 32.0, 30.0], rtol=1e-12)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\), got shape \(4,\)"):
        rgb.forward(np.zeros(4))


# --- lookup tables -------------------------------------------------------------------------


def _independent_errors(model: ResponseModel, size: int) -> tuple[float, float]:
    """(forward, roundtrip) max errors measured here, on random grids unlike the LUT's."""
    lut = model.to_lut(size)
    rng = np.random.default_rng(7)
    sat = model.saturation_lux
    e = np.concatenate([rng.uniform(0, 1.3 * sat, 300_000), np.geomspace(1e-9, sat, 100_003)])
    fwd = float(np.max(np.abs(lut.lookup_forward(e) - model.forward(e))))
    c = rng.uniform(model.black_level, model.max_code, 300_000)
    rt = float(np.max(np.abs(model.forward(lut.lookup_inverse(c)) - c)))
    return fwd, rt


@pytest.mark.parametrize("size", [16, 256, 1024])
@pytest.mark.parametrize(
    "model",
    [*MODELS, PowerResponse(scale=30.0, exponent=0.2), PowerResponse(scale=1e-5, exponent=2.2)],
    ids=[*IDS, "power-0.2", "power-2.2"],
)
def test_lut_reported_errors_bound_measured_errors(model: ResponseModel, size: int) -> None:
    lut = model.to_lut(size)
    fwd, rt = _independent_errors(model, size)
    assert fwd <= lut.forward_max_error + 1e-9
    assert rt <= lut.roundtrip_max_error + 1e-9
    # a monotone f keeps the roundtrip within one inverse cell
    assert lut.roundtrip_max_error <= 255.0 / (size - 1) + 1e-9
    # and the bound is tight: the independent grid gets close to it
    assert fwd >= 0.5 * lut.forward_max_error
    assert rt >= 0.9 * lut.roundtrip_max_error


@pytest.mark.parametrize("model", [LINEAR, POWER, PowerResponse(scale=30.0, exponent=0.2)])
def test_lut_of_linear_and_power_is_exact_up_to_float32(model: ResponseModel) -> None:
    lut = model.to_lut(1024)
    # the warp makes f linear in the table coordinate: only float32 rounding of codes is left
    assert lut.forward_max_error <= 255.0 * 2.0**-24 * 1.01
    assert lut.warp == (model.exponent if isinstance(model, PowerResponse) else 1.0)


def test_lut_of_dorf_table(dorf: np.ndarray) -> None:
    # agfa-scala-200x (58) is strongly non-power; a 1024-knot table of it
    table = dorf_table(dorf, 58)
    lut = table.to_lut(1024)
    fwd, rt = _independent_errors(table, 1024)
    assert fwd <= lut.forward_max_error + 1e-9
    assert rt <= lut.roundtrip_max_error + 1e-9
    assert lut.forward_max_error < 0.1
    assert lut.roundtrip_max_error < 0.25


def test_lut_layout_and_clamping() -> None:
    lut = TABLE.to_lut(64)
    assert lut.size == 64
    assert lut.forward.dtype == np.float32 and lut.inverse.dtype == np.float32
    assert lut.e_max == TABLE.saturation_lux
    assert lut.forward[0] == TABLE.black_level and lut.forward[-1] == 255.0
    assert lut.inverse[0] == 0.0 and lut.inverse[-1] == np.float32(TABLE.saturation_lux)
    np.testing.assert_array_equal(
        lut.lookup_forward([-1.0, math.nan, 1e12, math.inf]), [10.0, 10.0, 255.0, 255.0]
    )
    np.testing.assert_array_equal(
        lut.lookup_inverse([-1.0, 300.0]), [0.0, np.float32(TABLE.saturation_lux)]
    )
    with pytest.raises(ValueError, match="read-only"):
        lut.forward[0] = 1.0


def test_lut_needs_a_float32_saturation() -> None:
    model = PowerResponse(scale=0.1, exponent=0.05)  # saturates at 2550**20 ≈ 1e68 lux
    with pytest.raises(InputError, match="saturation_lux: expected a saturation illuminance"):
        model.to_lut()


@pytest.mark.parametrize("size", [1, 0, 2.5, True])
def test_lut_size_must_be_an_integer_of_at_least_two(size: object) -> None:
    with pytest.raises(InputError, match="size: expected an integer ≥ 2"):
        LINEAR.to_lut(size)  # type: ignore[arg-type]


def test_models_are_hashable_and_compare_by_value() -> None:
    same = TableResponse(lux=[10, 50, 100, 200, 300, 500], code=[20, 60, 100, 100, 150, 200])
    assert same == TABLE and hash(same) == hash(TABLE)
    assert TABLE != TABLE_FLAT_TOP
    rgb = RgbResponse(r=LINEAR, g=POWER, b=TABLE)
    assert len({rgb, RgbResponse(r=LINEAR, g=POWER, b=same)}) == 1


def _random_models(n: int) -> list[ResponseModel]:
    rng = np.random.default_rng(2024)
    models: list[ResponseModel] = []
    for _ in range(n):
        models.append(LinearResponse(gain=10 ** rng.uniform(-3, 1), offset=rng.uniform(0, 40)))
        offset, exponent, e_sat = (
            rng.uniform(0, 40),
            10 ** rng.uniform(-1.3, 0.5),
            10 ** rng.uniform(1, 5),
        )
        scale = (255.0 - offset) / e_sat**exponent
        models.append(PowerResponse(scale=scale, exponent=exponent, offset=offset))
        k = int(rng.integers(2, 30))
        lux = np.cumsum(rng.uniform(0.1, 100.0, k)) - (0.0 if rng.random() < 0.5 else 0.1)
        steps = rng.uniform(0, 20, k) * (rng.random(k) < 0.7)  # ~30 % flat steps
        code = np.minimum(np.cumsum(steps), 255.0)
        code[-1] = max(code[-1], code[0] + 1.0)
        models.append(TableResponse(lux=lux.tolist(), code=code.tolist()))
    return models


def test_random_models_roundtrip_and_lut_bounds() -> None:
    rng = np.random.default_rng(3)
    for model in _random_models(12):
        c = np.concatenate([[0.0, 255.0], rng.uniform(0.0, 255.0, 20_000)])
        expected = np.clip(c, model.black_level, model.max_code)
        np.testing.assert_allclose(model.forward(model.inverse(c)), expected, atol=1e-8)
        lut = model.to_lut(128)
        e = rng.uniform(0.0, 1.2 * model.saturation_lux, 50_000)
        assert np.max(np.abs(lut.lookup_forward(e) - model.forward(e))) <= (
            lut.forward_max_error + 1e-9
        )
        c = rng.uniform(model.black_level, model.max_code, 50_000)
        rt = np.max(np.abs(model.forward(lut.lookup_inverse(c)) - c))
        assert rt <= lut.roundtrip_max_error + 1e-9 <= 255.0 / 127 + 1e-9
