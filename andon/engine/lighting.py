"""The lighting state: the versioned document that operators edit live.

Units (DESIGN.md §3): positions in metres (world frame, Z up), intensities in candela,
angles in degrees, colours as linear RGB multipliers (1, 1, 1 = white).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from andon.engine.models import (
    BundlePath,
    Gain,
    Identifier,
    Intensity,
    NonNegative,
    Rgb,
    StrictModel,
    Vec3,
    parse_document,
    read_document,
    write_document,
)

# A light's physical radius keeps 1/d² finite (DESIGN.md §1: max(d², r²)). It must be at
# least this, so the largest possible 1/d² factor is 1e8 m⁻² whatever the geometry.
MIN_LIGHT_RADIUS = 1e-4


def _unit_direction(v: Vec3) -> Vec3:
    n = math.sqrt(v[0] ** 2 + v[1] ** 2 + v[2] ** 2)
    if n < 1e-9:
        raise ValueError(f"expected a non-zero direction, got {list(v)}")
    return (v[0] / n, v[1] / n, v[2] / n)


class _LightBase(StrictModel):
    id: Identifier
    position: Vec3
    intensity: Intensity | None = Field(
        default=100.0,
        description="Peak luminous intensity in cd. With an IES file, null means the file's "
        "own absolute candela values; a number rescales the distribution to that peak.",
    )
    color: Rgb = (1.0, 1.0, 1.0)
    radius: float = Field(
        default=0.02,
        ge=MIN_LIGHT_RADIUS,
        description="Physical radius in metres; illuminance uses max(d², radius²).",
    )
    ies: BundlePath | None = Field(
        default=None, description="IES LM-63 file of the scene bundle (photometric distribution)."
    )
    direction: Vec3 = Field(
        default=(0.0, 0.0, -1.0),
        description="Photometric axis (θ = 0 of the IES file; the spot's axis). Normalised.",
    )
    roll: float = Field(
        default=0.0,
        ge=-360.0,
        le=360.0,
        description="Degrees the photometric ψ = 0 plane is turned about `direction`.",
    )
    shadows: bool = True
    enabled: bool = True

    _normalise_direction = field_validator("direction")(_unit_direction)

    @model_validator(mode="after")
    def _intensity_given_without_ies(self) -> _LightBase:
        if self.intensity is None and self.ies is None:
            raise ValueError("intensity may be null only when an IES file gives the candela")
        return self


class PointLight(_LightBase):
    """An isotropic point light, or one with an IES distribution about `direction`."""

    kind: Literal["point"] = "point"


class SpotLight(_LightBase):
    """A spot: full intensity inside `inner_angle`, smooth (smoothstep in cos) fall-off to
    zero at `outer_angle`, both measured from `direction` in degrees."""

    kind: Literal["spot"] = "spot"
    inner_angle: float = Field(default=20.0, ge=0.0, lt=90.0)
    outer_angle: float = Field(default=30.0, gt=0.0, lt=90.0)

    @model_validator(mode="after")
    def _cone_ordered(self) -> SpotLight:
        if self.inner_angle > self.outer_angle:
            raise ValueError(
                f"expected inner_angle ≤ outer_angle, got {self.inner_angle} > {self.outer_angle}"
            )
        return self


class Emitter(_LightBase):
    """A glowing object: a point light inside a shell (a sphere of `shell_radius`, or a mesh
    of the scene scaled by `shell_radius` about the light). The shell is lit from inside;
    the light reaching the room is `transparency · I`. Shells cast no shadows."""

    kind: Literal["emitter"] = "emitter"
    transparency: float = Field(default=0.5, ge=0.0, le=1.0)
    shell_radius: float = Field(default=0.05, gt=0.0)
    shell_mesh: BundlePath | None = None
    shell_material: Identifier = "emitter"
    shadows: bool = True


Light = Annotated[PointLight | SpotLight | Emitter, Field(discriminator="kind")]


class BakedLightState(StrictModel):
    """Live scale and colour of one baked light (its position is fixed by the bake)."""

    scale: Gain = 1.0
    color: Rgb = (1.0, 1.0, 1.0)


class Glare(StrictModel):
    """Glare around emitters: Gaussian blur of the emitter layer added to the frame."""

    sigma: NonNegative = Field(default=1.0, description="Standard deviation in degrees.")
    strength: Gain = 1.0


class LightingState(StrictModel):
    """A snapshot of everything operators edit. `version` grows by one per accepted change."""

    format: Literal["andon.lighting/1"] = "andon.lighting/1"
    version: int = Field(default=0, ge=0)
    lights: tuple[Light, ...] = ()
    baked: dict[Identifier, BakedLightState] = Field(default_factory=dict)
    tone: Rgb = (1.0, 1.0, 1.0)
    glare: Glare = Glare()
    time: NonNegative = Field(default=0.0, description="Seconds; picks keyframed bakes.")

    @model_validator(mode="after")
    def _unique_ids(self) -> LightingState:
        seen: set[str] = set()
        for i, light in enumerate(self.lights):
            if light.id in seen:
                raise ValueError(f"lights[{i}].id: duplicate light id {light.id!r}")
            seen.add(light.id)
        return self

    def light(self, light_id: str) -> PointLight | SpotLight | Emitter:
        """The light with this id; KeyError if none."""
        for light in self.lights:
            if light.id == light_id:
                return light
        raise KeyError(light_id)

    @property
    def emitters(self) -> tuple[Emitter, ...]:
        return tuple(x for x in self.lights if isinstance(x, Emitter) and x.enabled)


def parse_lighting_state(data: str | bytes | dict[str, object], source: str) -> LightingState:
    """Validate a lighting-state document (JSON text or parsed object); InputError names
    every bad field with its JSON path and value."""
    return parse_document(LightingState, data, source)


def load_lighting_state(path: str | Path) -> LightingState:
    """Read and validate a lighting-state JSON file."""
    return read_document(LightingState, path, "lighting state")


def save_lighting_state(state: LightingState, path: str | Path) -> None:
    """Write `state` as indented JSON."""
    write_document(state, path)
