"""Shared pydantic building blocks of the scene and lighting-state formats.

Every model forbids unknown fields and rejects NaN and ±Inf, so a typo or a corrupt number
is reported with its JSON path instead of being carried into the renderer.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from andon.engine.errors import InputError


class StrictModel(BaseModel):
    """Base of every format model: unknown fields and non-finite numbers are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


# JSON arrays of three numbers; tuples keep the models hashable and immutable.
Vec3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]
NonNegative = Annotated[float, Field(ge=0.0)]
Rgb = tuple[NonNegative, NonNegative, NonNegative]
UnitRgb = tuple[
    Annotated[float, Field(ge=0.0, le=1.0)],
    Annotated[float, Field(ge=0.0, le=1.0)],
    Annotated[float, Field(ge=0.0, le=1.0)],
]
Identifier = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]


def format_validation_error(exc: ValidationError, source: str) -> InputError:
    """Turn a pydantic ValidationError into one InputError whose message lists each bad
    field as a JSON path with the value that came, e.g.
    ``scene.json: lights[2].intensity: Input should be greater than or equal to 0 (got -5)``.
    """
    lines = []
    for err in exc.errors(include_url=False):
        path = ""
        for part in err["loc"]:
            path += f"[{part}]" if isinstance(part, int) else (f".{part}" if path else str(part))
        got = err.get("input")
        shown = repr(got) if not isinstance(got, dict | list) else type(got).__name__
        if len(shown) > 80:
            shown = shown[:77] + "..."
        lines.append(f"{path or '<root>'}: {err['msg']} (got {shown})")
    return InputError("; ".join(lines), source)
