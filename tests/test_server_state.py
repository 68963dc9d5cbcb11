"""The lighting-state document: patches, the stale-edit rule, solo/mute, fades."""

from __future__ import annotations

import pytest

from andon.engine.demo import demo_state
from andon.engine.lighting import LightingState, PointLight
from andon.server.state import EditError, StateDoc, apply_ops, blend


def _doc() -> StateDoc:
    state = LightingState(lights=(PointLight(id="a", position=(0, 0, 1)),))
    return StateDoc.initial(state, "s", 10)


def test_every_edit_bumps_the_version_by_one_and_records_the_fields() -> None:
    doc = apply_ops(
        _doc(), [{"op": "update_light", "id": "a", "set": {"intensity": 5}}], author="x"
    )
    assert doc.version == 11 and doc.state.version == 11
    assert doc.changes == {"lights.a.intensity": (11, "x")}
    doc = apply_ops(
        doc, [{"op": "set_glare", "sigma": 3}, {"op": "set_time", "time": 2}], author="y"
    )
    assert doc.version == 12
    assert doc.state.glare.sigma == 3 and doc.state.time == 2


def test_ops_apply_together_or_not_at_all() -> None:
    doc = _doc()
    with pytest.raises(EditError) as info:
        apply_ops(
            doc,
            [{"op": "set_tone", "tone": [0, 0, 0]}, {"op": "remove_light", "id": "b"}],
            author="x",
        )
    assert info.value.code == "unknown" and info.value.field == "ops[1].id"
    assert doc.state.tone == (1.0, 1.0, 1.0)


def test_stale_rule_by_field_and_author() -> None:
    doc = apply_ops(
        _doc(), [{"op": "update_light", "id": "a", "set": {"color": [1, 0, 0]}}], author="alice"
    )
    with pytest.raises(EditError) as info:
        apply_ops(
            doc,
            [{"op": "update_light", "id": "a", "set": {"color": [0, 1, 0]}}],
            author="bob",
            base_version=10,
        )
    assert info.value.code == "stale" and info.value.field == "lights.a.color"
    merged = apply_ops(doc, [{"op": "set_tone", "tone": [1, 1, 1]}], author="bob", base_version=10)
    assert merged.version == 12
    own = apply_ops(
        doc,
        [{"op": "update_light", "id": "a", "set": {"color": [0, 0, 1]}}],
        author="alice",
        base_version=10,
    )
    assert own.state.lights[0].color == (0.0, 0.0, 1.0)
    with pytest.raises(EditError):  # replacing everything conflicts with any change since
        apply_ops(doc, [{"op": "replace", "state": {}}], author="bob", base_version=10)
    with pytest.raises(EditError) as info:
        apply_ops(doc, [{"op": "set_tone", "tone": [1, 1, 1]}], author="bob", base_version=99)
    assert info.value.field == "base_version"
    with pytest.raises(EditError) as info:  # older than the history kept
        apply_ops(doc, [{"op": "set_tone", "tone": [1, 1, 1]}], author="bob", base_version=3)
    assert info.value.code == "stale"


def test_solo_and_mute_shape_the_rendered_state_only() -> None:
    doc = StateDoc.initial(demo_state(), "demo", 1)
    doc = apply_ops(doc, [{"op": "solo", "id": "fairy"}], author="x")
    assert {x.id: x.enabled for x in doc.render_state().lights} == {
        "fairy": True,
        "table-spot": False,
        "downlight": False,
    }
    assert all(x.enabled for x in doc.state.lights)
    doc = apply_ops(
        doc, [{"op": "mute", "id": "fairy"}, {"op": "solo", "id": "fairy", "on": False}], author="x"
    )
    assert {x.id: x.enabled for x in doc.render_state().lights}["fairy"] is False
    doc = apply_ops(doc, [{"op": "remove_light", "id": "fairy"}], author="x")
    assert doc.mute == frozenset()


def test_a_light_can_change_kind() -> None:
    doc = apply_ops(
        _doc(),
        [{"op": "update_light", "id": "a", "set": {"kind": "spot", "outer_angle": 40}}],
        author="x",
    )
    assert doc.state.lights[0].kind == "spot"
    doc = apply_ops(doc, [{"op": "update_light", "id": "a", "set": {"kind": "point"}}], author="x")
    assert doc.state.lights[0].kind == "point"


def test_blend_interpolates_and_ends_exactly_at_the_target() -> None:
    a = demo_state()
    b = a.model_copy(
        update={
            "tone": (1.0, 1.0, 1.0),
            "lights": (
                a.lights[1].model_copy(update={"intensity": 100.0}),
                PointLight(id="new", position=(1, 1, 1)),
            ),
        }
    )
    half = blend(a, b, 0.5)
    ids = [x.id for x in half.lights]
    assert ids == ["fairy", "table-spot", "downlight", "new"]
    assert half.tone == pytest.approx((0.675, 0.675, 0.7))
    assert half.light("table-spot").intensity == pytest.approx(500.0)
    assert half.light("fairy").intensity == pytest.approx(3.0)  # fading out
    assert half.light("new").intensity == pytest.approx(50.0)  # fading in
    end = blend(a, b, 1.0)
    assert [x.id for x in end.lights] == ["table-spot", "new"] and end.tone == (1.0, 1.0, 1.0)


def test_a_stored_document_round_trips() -> None:
    doc = apply_ops(_doc(), [{"op": "mute", "id": "a"}], author="x")
    back = StateDoc.from_record(doc.to_record(), "s")
    assert back == doc


def test_random_ops_give_a_new_document_or_an_edit_error_naming_the_op() -> None:
    """Seeded random edits — every op kind and unknown ones, fields of every type (lists
    and objects where ids go, NaN, huge numbers), lights added of every kind — on the
    demo's state: each list of ops either gives a document one version later or raises an
    EditError naming a field under `ops[...]` (nothing else: a list as a baked light's id
    raised a TypeError, a 500 over REST), and the document edited stays as it was."""
    import random

    from andon.server.state import OPS

    doc = StateDoc.initial(demo_state(1.0), "demo", 7)
    before = doc.to_json()
    rng = random.Random(5)
    values: list[object] = [None, True, 0, -1, 2.5, 2**70, -1e300, float("nan"), float("inf")]
    values += ["", "fairy", "lantern", "x" * 300, [], [1], [0.5, 0.5, 0.5], {}, {"a": 1}]
    keys = ["op", "id", "light", "set", "tone", "sigma", "strength", "scale", "color", "time"]
    keys += ["on", "state", "kind", "position", "intensity", "direction", "enabled", "ies"]
    keys += ["shadows", "shell_radius", "transparency", "inner_angle", "outer_angle", "radius"]

    def value(depth: int = 0) -> object:
        r = rng.random()
        if depth < 2 and r < 0.15:
            return {rng.choice(keys): value(depth + 1) for _ in range(rng.randint(0, 4))}
        if depth < 2 and r < 0.2:
            return [value(depth + 1) for _ in range(rng.randint(0, 4))]
        return rng.choice(values)

    sane: list[dict[str, object]] = [
        {"op": "update_light", "id": "fairy", "set": {"intensity": 3.0}},
        {"op": "set_tone", "tone": [0.3, 0.3, 0.4]},
        {"op": "set_glare", "sigma": 2.0},
        {"op": "set_baked", "id": "lantern", "scale": 0.5},
        {"op": "mute", "id": "downlight"},
        {"op": "set_time", "time": 2.0},
    ]

    def op() -> dict[str, object]:
        if rng.random() < 0.5:
            return rng.choice(sane)
        kind = rng.choice([*OPS, "bogus", None])
        out: dict[str, object] = {"op": kind}
        out.update({rng.choice(keys): value() for _ in range(rng.randint(0, 4))})
        if kind == "update_light" and rng.random() < 0.7:
            out["id"] = rng.choice(["fairy", "table-spot", "downlight"])
            out["set"] = {rng.choice(keys[13:]): value() for _ in range(rng.randint(1, 3))}
        if kind == "add_light" and rng.random() < 0.7:
            light = {"id": f"n{rng.randint(0, 9)}", "kind": rng.choice(["point", "spot", "x"])}
            light["position"] = rng.choice([[1, 1, 1], [0, 0], [float("nan")] * 3])
            light.update({rng.choice(keys[13:]): value() for _ in range(rng.randint(0, 3))})
            out["light"] = light
        return out

    outcomes = {"applied": 0, "refused": 0}
    for _ in range(4000):
        ops = [op() for _ in range(rng.randint(1, 3))]
        try:
            new = apply_ops(doc, ops, author="fuzz")
        except EditError as exc:
            assert exc.field is not None and exc.field.startswith(("ops", "state")), exc
            outcomes["refused"] += 1
        else:
            assert new.version == doc.version + 1
            outcomes["applied"] += 1
    assert doc.to_json() == before
    assert min(outcomes.values()) > 100, outcomes  # both outcomes were exercised
