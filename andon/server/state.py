"""The shared lighting-state document, its edits (patches) and the stale-edit rule.

Pure logic, no I/O: `LiveState` (live.py) serialises edits, makes them durable and
broadcasts them.

A document is the engine's `LightingState` plus what operators toggle for A/B comparison
(`mute`, `solo`) and, per field, the version and author of its last change. Every accepted
edit, whatever it holds, bumps the version by exactly one.

An edit is a list of operations (see `OPS` and docs/operator-guide.md) applied together or
not at all. **The stale-edit rule**: an edit may name the version it was based on
(`base_version`). It is merged if every field it touches was last changed at or before
that version, or last changed by the same author (an operator dragging a light is never
refused because of their own earlier drags); otherwise the whole edit is refused with
code ``stale``, naming the first conflicting field, the version that changed it and the
current version, and nothing of it is applied. Fields are as fine as
``lights.<id>.<field>``, ``tone``, ``glare.sigma``, ``baked.<id>.scale``, ``mute.<id>``,
``solo.<id>``, ``time``; adding or removing a light touches ``lights.<id>`` and all of its
fields; ``replace`` touches everything. An edit without `base_version` is a blind write:
last writer wins.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar

from pydantic import ValidationError

from andon.engine.errors import InputError
from andon.engine.lighting import LightingState, parse_lighting_state
from andon.engine.models import format_validation_error
from andon.engine.scene import Scene

OPS = (
    "add_light",
    "remove_light",
    "update_light",
    "set_tone",
    "set_glare",
    "set_baked",
    "set_time",
    "mute",
    "solo",
    "replace",
)
MAX_OPS = 64
# How many field-change records a document keeps (old ones are forgotten first; an edit
# based on a version older than the oldest kept record is treated as touching a changed
# field).
MAX_CHANGE_RECORDS = 2048


class EditError(Exception):
    """A refused edit. code: ``invalid`` | ``unknown`` | ``conflict`` | ``stale`` |
    ``store_unavailable`` (the shared store cannot be reached: nothing was applied, or, if
    the message says so, it is unknown whether it was) | ``busy`` (other nodes kept
    committing first); status: the HTTP status that goes with it; field: the offending
    field path."""

    STATUS: ClassVar[dict[str, int]] = {
        "invalid": 422,
        "unknown": 404,
        "conflict": 409,
        "stale": 409,
        "store_unavailable": 503,
        "busy": 503,
    }

    def __init__(
        self,
        code: str,
        message: str,
        field: str | None = None,
        current_version: int | None = None,
    ) -> None:
        self.code = code
        self.message = message
        self.field = field
        self.current_version = current_version
        super().__init__(f"{field}: {message}" if field else message)

    @property
    def status(self) -> int:
        return self.STATUS.get(self.code, 400)

    def to_json(self) -> dict[str, Any]:
        return {
            "code": self.code,
            "message": self.message,
            "field": self.field,
            "current_version": self.current_version,
        }


@dataclass(frozen=True)
class StateDoc:
    """One immutable version of the document.

    state : the lighting state as edited (its `version` equals `version`).
    mute / solo : light ids. changes : field path → (version, author) of its last change.
    scene_id : the scene this state belongs to.
    """

    version: int
    state: LightingState
    scene_id: str
    mute: frozenset[str] = frozenset()
    solo: frozenset[str] = frozenset()
    changes: Mapping[str, tuple[int, str]] = field(default_factory=dict)
    floor: int = 0  # versions at or below this have no change records left

    def render_state(self) -> LightingState:
        """What the engine renders: lights muted, or not soloed while any is, disabled."""
        if not self.mute and not self.solo:
            return self.state
        lights = []
        for light in self.state.lights:
            off = light.id in self.mute or (bool(self.solo) and light.id not in self.solo)
            lights.append(light.model_copy(update={"enabled": False}) if off else light)
        return self.state.model_copy(update={"lights": tuple(lights)})

    def to_json(self) -> dict[str, Any]:
        """The document as clients see it (control broadcasts, GET /api/state)."""
        return {
            "version": self.version,
            "scene_id": self.scene_id,
            "state": self.state.model_dump(mode="json"),
            "mute": sorted(self.mute),
            "solo": sorted(self.solo),
        }

    def to_record(self) -> dict[str, Any]:
        """What the store keeps (the client view plus the change records)."""
        d = self.to_json()
        d["changes"] = {k: list(v) for k, v in self.changes.items()}
        d["floor"] = self.floor
        return d

    @classmethod
    def from_record(cls, rec: Mapping[str, Any], scene_id: str) -> StateDoc:
        state = parse_lighting_state(dict(rec["state"]), "stored state")
        version = int(rec["version"])
        changes = {str(k): (int(v[0]), str(v[1])) for k, v in dict(rec.get("changes", {})).items()}
        return cls(
            version=version,
            state=state.model_copy(update={"version": version}),
            scene_id=scene_id,
            mute=frozenset(rec.get("mute", ())),
            solo=frozenset(rec.get("solo", ())),
            changes=changes,
            floor=int(rec.get("floor", 0)),
        )

    @classmethod
    def initial(cls, state: LightingState, scene_id: str, version: int) -> StateDoc:
        """A fresh document for a scene (no change history: nothing is stale before it)."""
        return cls(version, state.model_copy(update={"version": version}), scene_id, floor=version)


def _field(where: str, key: str) -> str:
    return f"{where}.{key}"


def _related(a: str, b: str) -> bool:
    return a == "" or b == "" or a == b or a.startswith(b + ".") or b.startswith(a + ".")


def check_stale(doc: StateDoc, touched: Iterable[str], base: int | None, author: str) -> None:
    """Raise EditError('stale') if another author changed a touched field after `base`."""
    if base is None:
        return
    if base > doc.version:
        raise EditError(
            "invalid",
            f"expected base_version ≤ the current version {doc.version}, got {base}",
            "base_version",
            doc.version,
        )
    if base == doc.version:
        return
    touched = list(touched)
    if base < doc.floor:
        raise EditError(
            "stale",
            f"based on version {base}, older than the change history kept (from {doc.floor}); "
            f"reload the state (now version {doc.version}) and edit again",
            touched[0] if touched else None,
            doc.version,
        )
    for path, (version, who) in doc.changes.items():
        if version <= base or who == author:
            continue
        for t in touched:
            if _related(t, path):
                raise EditError(
                    "stale",
                    f"expected no change since version {base}, but another operator changed "
                    f"{path or 'the whole state'} in version {version} "
                    f"(now version {doc.version})",
                    t or path,
                    doc.version,
                )


def _need(op: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in op:
        raise EditError("invalid", "expected this field, got nothing", _field(where, key))
    return op[key]


def _need_id(op: Mapping[str, Any], where: str) -> str:
    """The op's `id`: a string (a list or object there names nothing and cannot be looked up)."""
    value = _need(op, "id", where)
    if not isinstance(value, str):
        raise EditError("invalid", f"expected an id (a string), got {value!r}", _field(where, "id"))
    return value


def _light_index(lights: list[dict[str, Any]], light_id: Any, where: str) -> int:
    for i, light in enumerate(lights):
        if light["id"] == light_id:
            return i
    known = [x["id"] for x in lights]
    raise EditError("unknown", f"unknown light {light_id!r} (known: {known})", where)


def _rgb(value: Any, where: str) -> list[float]:
    if (
        not isinstance(value, list | tuple)
        or len(value) != 3
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    ):
        raise EditError("invalid", f"expected [r, g, b] numbers, got {value!r}", where)
    return [float(v) for v in value]


def apply_ops(
    doc: StateDoc,
    ops: Any,
    *,
    author: str,
    base_version: int | None = None,
    scene: Scene | None = None,
) -> StateDoc:
    """The document after `ops`, one version later; EditError (nothing applied) if any op
    is invalid, names something unknown, or is stale by the module's rule."""
    if not isinstance(ops, list) or not ops:
        raise EditError("invalid", f"expected a non-empty list of operations, got {ops!r}", "ops")
    if len(ops) > MAX_OPS:
        raise EditError("invalid", f"expected at most {MAX_OPS} operations, got {len(ops)}", "ops")
    data = doc.state.model_dump(mode="json")
    lights: list[dict[str, Any]] = data["lights"]
    mute, solo = set(doc.mute), set(doc.solo)
    touched: list[str] = []
    for i, op in enumerate(ops):
        where = f"ops[{i}]"
        if not isinstance(op, dict):
            raise EditError("invalid", f"expected an object, got {type(op).__name__}", where)
        kind = op.get("op")
        if kind not in OPS:
            raise EditError(
                "invalid", f"expected op one of {list(OPS)}, got {kind!r}", _field(where, "op")
            )
        if kind == "add_light":
            light = _need(op, "light", where)
            if not isinstance(light, dict) or "id" not in light:
                raise EditError(
                    "invalid", "expected a light object with an id", _field(where, "light")
                )
            if any(x["id"] == light["id"] for x in lights):
                raise EditError(
                    "conflict", f"a light {light['id']!r} exists already", _field(where, "light.id")
                )
            lights.append(dict(light))
            touched.append(f"lights.{light['id']}")
        elif kind == "remove_light":
            lid = _need(op, "id", where)
            lights.pop(_light_index(lights, lid, _field(where, "id")))
            mute.discard(lid)
            solo.discard(lid)
            touched.append(f"lights.{lid}")
        elif kind == "update_light":
            lid = _need(op, "id", where)
            changes = _need(op, "set", where)
            if not isinstance(changes, dict) or not changes:
                raise EditError(
                    "invalid", "expected an object of fields to set", _field(where, "set")
                )
            if "id" in changes and changes["id"] != lid:
                raise EditError(
                    "invalid",
                    "a light's id cannot change: remove it and add another",
                    _field(where, "set.id"),
                )
            j = _light_index(lights, lid, _field(where, "id"))
            merged = {**lights[j], **changes}
            if "kind" in changes and changes["kind"] != lights[j].get("kind"):
                merged = _convert_kind(merged, str(changes["kind"]))
            lights[j] = merged
            touched.extend(f"lights.{lid}.{k}" for k in changes)
        elif kind == "set_tone":
            data["tone"] = _rgb(_need(op, "tone", where), _field(where, "tone"))
            touched.append("tone")
        elif kind == "set_glare":
            keys = [k for k in ("sigma", "strength") if k in op]
            if not keys:
                raise EditError("invalid", "expected sigma and/or strength", where)
            for k in keys:
                data["glare"][k] = op[k]
                touched.append(f"glare.{k}")
        elif kind == "set_baked":
            bid = _need_id(op, where)
            if scene is not None and bid not in {b.id for b in scene.baked_lights}:
                known = [b.id for b in scene.baked_lights]
                raise EditError(
                    "unknown", f"unknown baked light {bid!r} (known: {known})", _field(where, "id")
                )
            entry = dict(data["baked"].get(bid, {"scale": 1.0, "color": [1.0, 1.0, 1.0]}))
            keys = [k for k in ("scale", "color") if k in op]
            if not keys:
                raise EditError("invalid", "expected scale and/or color", where)
            for k in keys:
                entry[k] = op[k]
                touched.append(f"baked.{bid}.{k}")
            data["baked"][bid] = entry
        elif kind == "set_time":
            data["time"] = _need(op, "time", where)
            touched.append("time")
        elif kind in ("mute", "solo"):
            lid = _need(op, "id", where)
            _light_index(lights, lid, _field(where, "id"))
            on = op.get("on", True)
            if not isinstance(on, bool):
                raise EditError(
                    "invalid", f"expected true or false, got {on!r}", _field(where, "on")
                )
            target = mute if kind == "mute" else solo
            (target.add if on else target.discard)(lid)
            touched.append(f"{kind}.{lid}")
        else:  # replace
            new = _need(op, "state", where)
            if not isinstance(new, dict):
                raise EditError(
                    "invalid", "expected a lighting-state object", _field(where, "state")
                )
            data = {**new, "version": doc.version}
            data.setdefault("lights", [])
            lights = data["lights"] = list(data["lights"])
            ids = {x.get("id") for x in lights if isinstance(x, dict)}
            for name, target in (("mute", mute), ("solo", solo)):
                if name in op:
                    given = op[name]
                    if not isinstance(given, list) or not all(isinstance(x, str) for x in given):
                        raise EditError(
                            "invalid",
                            f"expected a list of light ids, got {given!r}",
                            _field(where, name),
                        )
                    target.clear()
                    target.update(given)
            mute &= ids
            solo &= ids
            touched.append("")
    check_stale(doc, touched, base_version, author)
    version = doc.version + 1
    data["version"] = version
    try:
        state = LightingState.model_validate(data)
    except ValidationError as exc:
        err = format_validation_error(exc, "state")
        raise EditError("invalid", err.message, _first_path(exc), doc.version) from None
    if scene is not None:
        try:
            scene.check_state(state, "state")
        except InputError as exc:
            raise EditError("invalid", exc.message, exc.where, doc.version) from None
    changes = dict(doc.changes)
    for t in touched:
        if t == "":
            changes = {}
        changes[t] = (version, author)
    floor = doc.floor
    if len(changes) > MAX_CHANGE_RECORDS:
        ordered = sorted(changes.items(), key=lambda kv: kv[1][0])
        cut = len(changes) - MAX_CHANGE_RECORDS
        floor = max(floor, ordered[cut - 1][1][0])
        changes = dict(ordered[cut:])
    return StateDoc(version, state, doc.scene_id, frozenset(mute), frozenset(solo), changes, floor)


def _first_path(exc: ValidationError) -> str:
    err = exc.errors(include_url=False)[0]
    path = "state"
    for part in err["loc"]:
        path += f"[{part}]" if isinstance(part, int) else f".{part}"
    return path


_KIND_FIELDS = {
    "point": set(),
    "spot": {"inner_angle", "outer_angle"},
    "emitter": {"transparency", "shell_radius", "shell_mesh", "shell_material"},
}


def _convert_kind(light: dict[str, Any], kind: str) -> dict[str, Any]:
    """A light changing kind keeps the common fields and drops the old kind's own."""
    if kind not in _KIND_FIELDS:
        return light
    own = set().union(*_KIND_FIELDS.values()) - _KIND_FIELDS[kind]
    return {k: v for k, v in light.items() if k not in own}


# -- fades ---------------------------------------------------------------------------------

_NUMERIC_LIGHT_FIELDS = (
    "position",
    "intensity",
    "color",
    "radius",
    "direction",
    "inner_angle",
    "outer_angle",
    "transparency",
    "shell_radius",
)


def _lerp(a: Any, b: Any, w: float) -> Any:
    if isinstance(a, list | tuple) and isinstance(b, list | tuple) and len(a) == len(b):
        return [_lerp(x, y, w) for x, y in zip(a, b, strict=True)]
    if isinstance(a, int | float) and isinstance(b, int | float):
        return (1.0 - w) * float(a) + w * float(b)
    return b if w >= 1.0 else a


def blend(a: LightingState, b: LightingState, w: float) -> LightingState:
    """The state a fraction `w` ∈ [0, 1] of the way from `a` to `b` (a cue's cross-fade).

    Numbers (positions, intensities, colours, angles, tone, glare, baked scale and colour)
    are interpolated linearly, directions renormalised; a light only in `b` fades in from
    zero intensity, one only in `a` fades out and is gone at w = 1; other fields (kind, IES
    file, shadows) switch at w = 1. At w = 1 the result is `b` exactly (version aside).
    """
    w = min(max(w, 0.0), 1.0)
    if w >= 1.0:
        return b.model_copy(update={"version": a.version})
    da, db = a.model_dump(mode="json"), b.model_dump(mode="json")
    a_lights = {x["id"]: x for x in da["lights"]}
    b_lights = {x["id"]: x for x in db["lights"]}
    out_lights = []
    for lid, la in a_lights.items():
        lb = b_lights.get(lid)
        if lb is None:  # fading out
            la = dict(la)
            if la.get("intensity") is not None:
                la["intensity"] = (1.0 - w) * la["intensity"]
            out_lights.append(la)
            continue
        if lb.get("kind") != la.get("kind"):
            out_lights.append(la)
            continue
        mixed = dict(la)
        for k in _NUMERIC_LIGHT_FIELDS:
            if k in la and k in lb and la[k] is not None and lb[k] is not None:
                mixed[k] = _lerp(la[k], lb[k], w)
        if mixed.get("kind") == "spot" and mixed["inner_angle"] > mixed["outer_angle"]:
            mixed["inner_angle"] = mixed["outer_angle"]
        d = mixed.get("direction")
        if d is not None and math.sqrt(sum(c * c for c in d)) < 1e-6:
            mixed["direction"] = lb["direction"]
        out_lights.append(mixed)
    for lid, lb in b_lights.items():
        if lid not in a_lights:  # fading in
            lb = dict(lb)
            if lb.get("intensity") is not None:
                lb["intensity"] = w * lb["intensity"]
            out_lights.append(lb)
    baked = {}
    for bid in set(da["baked"]) | set(db["baked"]):
        unit = {"scale": 1.0, "color": [1.0, 1.0, 1.0]}
        ea, eb = da["baked"].get(bid, unit), db["baked"].get(bid, unit)
        baked[bid] = {
            "scale": _lerp(ea["scale"], eb["scale"], w),
            "color": _lerp(ea["color"], eb["color"], w),
        }
    mixed_state = {
        "version": a.version,
        "lights": out_lights,
        "baked": baked,
        "tone": _lerp(da["tone"], db["tone"], w),
        "glare": {
            "sigma": _lerp(da["glare"]["sigma"], db["glare"]["sigma"], w),
            "strength": _lerp(da["glare"]["strength"], db["glare"]["strength"], w),
        },
        "time": _lerp(da["time"], db["time"], w),
    }
    return LightingState.model_validate(mixed_state)
