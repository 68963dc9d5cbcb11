"""Shared pydantic building blocks of the scene and lighting-state formats.

Every model forbids unknown fields and rejects NaN and ±Inf, so a typo or a corrupt number
is reported with its JSON path instead of being carried into the renderer.
"""

from __future__ import annotations

import json
from pathlib import Path, PurePosixPath
from typing import Annotated, TypeVar

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from andon.engine.errors import InputError
from andon.engine.geometry import COORD_MAX


class StrictModel(BaseModel):
    """Base of every format model: unknown fields and non-finite numbers are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


PATH_PART_MAX = 255
PATH_MAX = 1024


def _bundle_path(value: str) -> str:
    """A path inside the scene bundle: relative, '/'-separated, never leaving the bundle."""
    if not value or "\\" in value or "\x00" in value:
        raise ValueError(f"expected a relative '/'-separated path, got {value!r}")
    p = PurePosixPath(value)
    if p.is_absolute() or (p.parts and p.parts[0].endswith(":")):
        raise ValueError(f"expected a path relative to the scene folder, got {value!r}")
    if ".." in p.parts:
        raise ValueError(f"path escapes the scene folder: {value!r}")
    # no file system holds longer names (the lookup itself would fail, not report absence)
    if any(len(part.encode("utf-8")) > PATH_PART_MAX for part in p.parts):
        raise ValueError(f"expected path parts of at most {PATH_PART_MAX} bytes, got {value!r}")
    if len(value.encode("utf-8")) > PATH_MAX:
        raise ValueError(f"expected a path of at most {PATH_MAX} bytes, got {len(value)} chars")
    return value


BundlePath = Annotated[str, AfterValidator(_bundle_path)]


# JSON arrays of three numbers; tuples keep the models hashable and immutable. Positions,
# directions and translations alike stay within ±COORD_MAX (geometry.py).
Coordinate = Annotated[float, Field(ge=-COORD_MAX, le=COORD_MAX)]
Vec3 = tuple[Coordinate, Coordinate, Coordinate]
Quaternion = tuple[float, float, float, float]
NonNegative = Annotated[float, Field(ge=0.0)]
# Bounds that keep every product the GPU forms in float32 (at most 3.4e38) finite: a peak
# intensity of at most INTENSITY_MAX cd (a million times the brightest case DESIGN.md §4
# holds to), colours, tones and other gains at most GAIN_MAX, so I·c / r_min² ≤ 1e29 lux.
INTENSITY_MAX = 1e15
GAIN_MAX = 1e6
Gain = Annotated[float, Field(ge=0.0, le=GAIN_MAX)]
Intensity = Annotated[float, Field(ge=0.0, le=INTENSITY_MAX)]
Rgb = tuple[Gain, Gain, Gain]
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


M = TypeVar("M", bound=BaseModel)


def parse_document(model: type[M], data: str | bytes | dict[str, object], source: str) -> M:
    """Validate a JSON document (text or parsed object) as `model`; InputError names every
    bad field with its JSON path and value, prefixed by `source`."""
    try:
        if isinstance(data, dict):
            return model.model_validate(data)
        return model.model_validate_json(data)
    except ValidationError as exc:
        raise format_validation_error(exc, source) from None


def read_document(model: type[M], path: str | Path, what: str) -> M:
    """Read and validate a JSON file as `model` (`what` names it in the error)."""
    p = Path(path)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read {what}: {exc.strerror}", str(p)) from None
    return parse_document(model, text, str(p))


def write_document(doc: BaseModel, path: str | Path) -> None:
    """Write a model as indented JSON."""
    Path(path).write_text(json.dumps(doc.model_dump(mode="json"), indent=2) + "\n")
