"""Scene and lighting-state validation: errors name the field and the bad value."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from andon.engine.bundle import load_bundle
from andon.engine.errors import InputError
from andon.engine.lighting import LightingState, parse_lighting_state
from andon.engine.scene import parse_scene, scene_json_schema
from tests.conftest import BundleMaker, box, linear_material, plane


def scene_doc(**fields: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "name": "s",
        "materials": [linear_material("wall"), linear_material("bg")],
        "surface": [{"mesh": "room.ply", "material": "wall"}],
        "default_material": "bg",
    }
    doc.update(fields)
    return doc


def test_minimal_scene_round_trips_through_json() -> None:
    scene = parse_scene(scene_doc(), "scene.json")
    again = parse_scene(json.dumps(scene.model_dump(mode="json")), "scene.json")
    assert again == scene


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"default_material": "nope"}, "default_material: unknown material id 'nope'"),
        (
            {"surface": [{"mesh": "room.ply", "material": "stone"}]},
            "surface[0].material: unknown material id 'stone'",
        ),
        (
            {"surface": [{"mesh": "../outside.ply", "material": "wall"}]},
            "path escapes the scene folder",
        ),
        ({"surface": [{"mesh": "/etc/passwd", "material": "wall"}]}, "expected a path relative"),
        (
            {"surface": [{"mesh": "x" * 300 + ".ply", "material": "wall"}]},
            "expected path parts of at most 255 bytes",
        ),
        (
            {"cg_objects": [{"id": "c", "mesh": "c.ply", "placement": {"scale": 1e9}}]},
            "placement.scale: Input should be less than or equal to 10000000",
        ),
        ({"surface": []}, "surface: Tuple should have at least 1 item"),
        (
            {"cg_real_illuminance": [1.0, -2.0, 3.0]},
            "cg_real_illuminance[1]: Input should be greater than or equal to 0 (got -2.0)",
        ),
        (
            {
                "materials": [
                    linear_material("wall"),
                    linear_material("wall"),
                    linear_material("bg"),
                ]
            },
            "materials[1]: duplicate id 'wall'",
        ),
        ({"colour": 3}, "colour: Extra inputs are not permitted"),
    ],
)
def test_scene_errors_name_the_field_and_value(fields: dict[str, Any], message: str) -> None:
    with pytest.raises(InputError) as info:
        parse_scene(scene_doc(**fields), "scene.json")
    assert message in str(info.value)
    assert str(info.value).startswith("scene.json: ")


def test_nan_and_inf_are_rejected_with_their_path() -> None:
    text = json.dumps(scene_doc(cg_real_illuminance=[1.0, 2.0, 3.0])).replace("3.0]", "NaN]")
    with pytest.raises(
        InputError, match=r"cg_real_illuminance\[2\]: Input should be a finite number"
    ):
        parse_scene(text, "scene.json")
    mats = [
        {
            "id": "wall",
            "response": {
                "r": {"kind": "linear", "gain": float("inf"), "offset": 0},
                "g": {"kind": "linear", "gain": 1, "offset": 0},
                "b": {"kind": "linear", "gain": 1, "offset": 0},
            },
        },
        linear_material("bg"),
    ]
    with pytest.raises(InputError, match=r"materials\[0\]\.response\.r"):
        parse_scene(scene_doc(materials=mats), "scene.json")


def state_doc(**light: Any) -> dict[str, Any]:
    base = {"kind": "point", "id": "l", "position": [0, 0, 2], "intensity": 10}
    base.update(light)
    return {"lights": [base]}


@pytest.mark.parametrize(
    ("light", "message"),
    [
        (
            {"intensity": -5},
            "lights[0].point.intensity: Input should be greater than or equal to 0 (got -5)",
        ),
        (
            {"kind": "emitter", "transparency": 1.5},
            "lights[0].emitter.transparency: Input should be less than or equal to 1 (got 1.5)",
        ),
        (
            {"kind": "emitter", "transparency": -0.1},
            "transparency: Input should be greater than or equal to 0",
        ),
        ({"position": [0, 0]}, "lights[0].point.position"),
        # past them float32 overflows in the engine (a NaN frame)
        ({"intensity": 1e20}, "intensity: Input should be less than or equal to 1000000000000000"),
        ({"color": [1, 1e9, 1]}, "color[1]: Input should be less than or equal to 1000000 (got"),
        # far beyond any room, float32 overflows and the frame would turn NaN
        (
            {"position": [1e300, 0, 1]},
            "position[0]: Input should be less than or equal to 10000000 (got 1e+300)",
        ),
        ({"radius": 0}, "radius: Input should be greater than or equal to 0.0001"),
        ({"direction": [0, 0, 0]}, "expected a non-zero direction"),
        (
            {"kind": "spot", "inner_angle": 40, "outer_angle": 30},
            "expected inner_angle ≤ outer_angle",
        ),
        ({"kind": "laser"}, "does not match any of the expected tags"),
        ({"intensity": None}, "intensity may be null only when an IES file gives the candela"),
    ],
)
def test_lighting_state_errors_name_the_field_and_value(
    light: dict[str, Any], message: str
) -> None:
    with pytest.raises(InputError) as info:
        parse_lighting_state(state_doc(**light), "state.json")
    assert message in str(info.value)


def test_lighting_state_rejects_nan_duplicates_and_negative_version() -> None:
    with pytest.raises(
        InputError, match=r"lights\[0\]\.point\.position\[2\]: Input should be a finite number"
    ):
        parse_lighting_state(
            '{"lights": [{"kind": "point", "id": "a", "position": [0, 0, NaN]}]}', "s"
        )
    two = {"lights": [state_doc()["lights"][0], state_doc()["lights"][0]]}
    with pytest.raises(InputError, match="duplicate light id 'l'"):
        parse_lighting_state(two, "s")
    with pytest.raises(InputError, match="version"):
        parse_lighting_state({"version": -1}, "s")


def test_directions_are_normalised_and_defaults_documented() -> None:
    state = parse_lighting_state(state_doc(kind="spot", direction=[0, 3, -4]), "s")
    light = state.lights[0]
    assert light.direction == pytest.approx((0.0, 0.6, -0.8))
    assert LightingState().tone == (1.0, 1.0, 1.0)
    assert LightingState().version == 0


def test_state_checked_against_scene(make_bundle: BundleMaker) -> None:
    bundle = load_bundle(make_bundle({"floor.ply": plane(2.0)}))
    state = parse_lighting_state(state_doc(kind="emitter", shell_material="glow"), "state.json")
    with pytest.raises(
        InputError, match=r"state.json: lights\[0\].shell_material: unknown material id 'glow'"
    ):
        bundle.scene.check_state(state, "state.json")
    baked = parse_lighting_state({"baked": {"lamp": {"scale": 1}}}, "state.json")
    with pytest.raises(InputError, match="unknown baked light 'lamp'"):
        bundle.scene.check_state(baked, "state.json")


def test_schema_covers_scene_and_state_and_docs_copy_is_current() -> None:
    schema = scene_json_schema()
    defs = schema["$defs"]
    assert isinstance(defs, dict)
    assert {"Scene", "LightingState"} <= set(defs)
    scene_props = defs["Scene"]["properties"]
    assert {
        "materials",
        "surface",
        "cg_objects",
        "baked_lights",
        "rigs",
        "default_material",
    } <= set(scene_props)
    docs = Path(__file__).resolve().parents[1] / "docs" / "scene.schema.json"
    assert json.loads(docs.read_text(encoding="utf-8")) == schema, (
        "docs/scene.schema.json is stale: run `andon scene schema --out docs/scene.schema.json`"
    )


def test_mesh_that_does_not_parse_names_the_file(make_bundle: BundleMaker, tmp_path: Path) -> None:
    scene = make_bundle({"floor.ply": plane(2.0)})
    (scene.parent / "floor.ply").write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 9\n"
    )
    with pytest.raises(InputError, match=r"floor.ply: mesh does not parse"):
        load_bundle(scene)


def test_mesh_with_no_triangles_and_bad_indices(make_bundle: BundleMaker) -> None:
    from andon.engine.meshes import mesh_from_parts

    with pytest.raises(InputError, match="mesh has no triangles"):
        mesh_from_parts([("empty", np.zeros((3, 3)), np.zeros((0, 3), int))], "empty.ply")
    with pytest.raises(InputError, match=r"face indices must lie in \[0, 2\], got \[0, 7\]"):
        mesh_from_parts([("p", np.eye(3), np.array([[0, 1, 7]]))], "bad.ply")
    with pytest.raises(InputError, match="vertex 1 is not finite"):
        mesh_from_parts(
            [("p", np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))],
            "nan.ply",
        )
    with pytest.raises(InputError, match=r"vertex 2 lies beyond ±1e\+07 m"):
        mesh_from_parts(
            [("p", np.array([[0, 0, 0], [1, 0, 0], [0, 1e300, 0]]), np.array([[0, 1, 2]]))],
            "far.ply",
        )
    with pytest.raises(InputError, match=r"all 1 are degenerate"):
        mesh_from_parts(
            [("p", np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]]), np.array([[0, 1, 2]]))], "line.ply"
        )


def test_unknown_format_and_missing_file(make_bundle: BundleMaker) -> None:
    from andon.engine.meshes import load_mesh

    with pytest.raises(InputError, match=r"unknown mesh format '\.fbx'"):
        load_mesh("room.fbx")
    with pytest.raises(InputError, match="mesh file not found"):
        load_mesh("nowhere.ply")


def test_obj_parts_map_to_materials(tmp_path: Path) -> None:
    obj = tmp_path / "room.obj"
    obj.write_text(
        "mtllib room.mtl\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\n"
        "usemtl floorcloth\nf 1 2 3\nf 1 3 4\n"
        "usemtl wallpaint\nf 1 2 6\nf 1 6 5\n"
    )
    (tmp_path / "room.mtl").write_text(
        "newmtl floorcloth\nKd 0.5 0.5 0.5\nnewmtl wallpaint\nKd 0.8 0.8 0.8\n"
    )
    doc = scene_doc(
        materials=[linear_material("tatami"), linear_material("plaster"), linear_material("bg")],
        surface=[
            {"mesh": "room.obj", "materials": {"floorcloth": "tatami", "wallpaint": "plaster"}}
        ],
    )
    (tmp_path / "scene.json").write_text(json.dumps(doc))
    bundle = load_bundle(tmp_path)
    names = [bundle.scene.materials[i].id for i in bundle.surface.face_material]
    assert sorted(names) == ["plaster", "plaster", "tatami", "tatami"]
    # a floor face (z = 0) is tatami, a wall face (y = 0) plaster
    normals = bundle.surface.face_normals()
    for n, name in zip(normals, names, strict=True):
        assert name == ("tatami" if abs(n[2]) > 0.9 else "plaster")
    doc["surface"] = [{"mesh": "room.obj", "materials": {"floorcloth": "tatami"}}]
    (tmp_path / "scene.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="mesh part 'wallpaint' has no material"):
        load_bundle(tmp_path)


def test_gltf_meshes_load_with_their_node_transforms(tmp_path: Path) -> None:
    import trimesh

    box = trimesh.creation.box(extents=(1, 1, 1))
    sc = trimesh.Scene()
    sc.add_geometry(
        box,
        node_name="crate",
        geom_name="crate",
        transform=trimesh.transformations.translation_matrix([5, 0, 0]),
    )
    (tmp_path / "crate.glb").write_bytes(sc.export(file_type="glb"))
    doc = scene_doc(surface=[{"mesh": "crate.glb", "material": "wall"}])
    (tmp_path / "scene.json").write_text(json.dumps(doc))
    bundle = load_bundle(tmp_path)
    assert bundle.surface.n_faces == 12
    np.testing.assert_allclose(bundle.surface.vertices.mean(axis=0), [5, 0, 0], atol=1e-6)


def test_lightmap_shape_and_uv_count_checked(make_bundle: BundleMaker) -> None:
    scene = make_bundle(
        {"floor.ply": plane(2.0)},
        lightmap_uv="uv.npy",
        baked_lights=[{"id": "lamp", "lightmap": "lamp.npy"}],
    )
    root = scene.parent
    np.save(root / "uv.npy", np.zeros((3, 3, 2), np.float32))
    np.save(root / "lamp.npy", np.zeros((4, 4, 3), np.float32))
    with pytest.raises(
        InputError, match=r"uv.npy: expected \(2, 3, 2\) uv per surface triangle corner"
    ):
        load_bundle(scene)
    np.save(root / "uv.npy", np.zeros((2, 3, 2), np.float32))
    np.save(root / "lamp.npy", np.zeros((4, 4), np.float32))
    with pytest.raises(InputError, match=r"lamp.npy: expected a \(height, width, 3\) lightmap"):
        load_bundle(scene)
    np.save(root / "lamp.npy", np.full((4, 4, 3), -1.0, np.float32))
    with pytest.raises(InputError, match="illuminance must be ≥ 0"):
        load_bundle(scene)
    (root / "lamp.npy").write_bytes(b"not numpy")
    with pytest.raises(InputError, match=r"not a readable \.npy array"):
        load_bundle(scene)


def test_mangled_bundles_are_refused_with_input_errors(make_bundle: BundleMaker) -> None:
    """Seeded mutations of a bundle — fields of scene.json removed or given values of
    every type (NaN, 1e308, huge and escaping paths, lists, objects), mesh, lightmap and
    uv bytes flipped, truncated or replaced — either load or raise InputError, nothing
    else (a 300-character path raised OSError, a vertex at 1e308 OverflowError, a mangled
    .npy header the tokenizer's TokenError)."""
    import random
    import shutil

    v, f = plane(2.0)
    uv = np.array([[[0, 0], [1, 0], [1, 1]], [[0, 0], [1, 1], [0, 1]]], dtype=np.float32)
    scene = make_bundle(
        {"floor.ply": (v, f)},
        cg={"crate.ply": box((-0.2, -0.2, 0.0), (0.2, 0.2, 0.4))},
        lightmap_uv="uv.npy",
        baked_lights=[{"id": "lamp", "lightmap": "lamp.npy"}],
    )
    np.save(scene.parent / "uv.npy", uv)
    np.save(scene.parent / "lamp.npy", np.ones((8, 8, 3), np.float32))
    source = scene.parent
    base = json.loads(scene.read_text())
    rng = random.Random(9)
    values: list[Any] = [None, True, 0, -1, 1e308, math.nan, math.inf, "", "../x", "/etc/x"]
    values += ["x" * 300, "crate.ply", [], [1], [0, 0, 0], {}, {"a": 1}, 2**70]

    def mutate(doc: Any) -> Any:
        if isinstance(doc, dict) and doc:
            doc, key = dict(doc), rng.choice(list(doc))
            r = rng.random()
            if r < 0.2:
                del doc[key]
            else:
                doc[key] = mutate(doc[key]) if r < 0.6 else rng.choice(values)
            return doc
        if isinstance(doc, list) and doc:
            doc, i = list(doc), rng.randrange(len(doc))
            doc[i] = mutate(doc[i]) if rng.random() < 0.6 else rng.choice(values)
            return doc
        return rng.choice(values)

    outcomes = {"loaded": 0, "refused": 0}
    for k in range(150):
        work = source.parent / f"mangled{k % 2}"
        shutil.rmtree(work, ignore_errors=True)
        shutil.copytree(source, work)
        if rng.random() < 0.6:
            doc = base
            for _ in range(rng.randint(1, 3)):
                doc = mutate(doc)
            (work / "scene.json").write_text(json.dumps(doc))
        else:
            target = work / rng.choice(["floor.ply", "crate.ply", "uv.npy", "lamp.npy"])
            data = bytearray(target.read_bytes())
            for _ in range(rng.randint(1, 20)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            if rng.random() < 0.3:
                data = data[: rng.randrange(len(data) + 1)]
            target.write_bytes(bytes(data))
        try:
            load_bundle(work / "scene.json")
            outcomes["loaded"] += 1
        except InputError:
            outcomes["refused"] += 1
    assert min(outcomes.values()) >= 5, outcomes  # both outcomes exercised
