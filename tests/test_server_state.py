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
