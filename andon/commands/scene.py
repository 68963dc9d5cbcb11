"""`andon scene`: validate a scene bundle or lighting state, export the JSON Schema."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def configure(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    v = sub.add_parser("validate", help="load a scene bundle and every file it names")
    v.add_argument("scene", help="scene.json or the folder holding it")
    v.add_argument("--state", help="a lighting-state JSON to check against the scene")
    v.add_argument("--json", action="store_true", help="print a JSON report")
    s = sub.add_parser("schema", help="print (or write) the JSON Schema of the formats")
    s.add_argument("--out", help="write to this file instead of stdout")


def run(args: argparse.Namespace) -> int:
    from andon.engine.scene import scene_json_schema

    if args.action == "schema":
        text = json.dumps(scene_json_schema(), indent=2, ensure_ascii=False) + "\n"
        if args.out:
            Path(args.out).write_text(text, encoding="utf-8")
        else:
            print(text, end="")
        return 0

    from andon.engine.bundle import load_bundle
    from andon.engine.lighting import load_lighting_state

    bundle = load_bundle(args.scene)
    state_version = None
    if args.state:
        state = load_lighting_state(args.state)
        bundle.scene.check_state(state, args.state)
        for light in state.lights:
            if light.ies is not None:
                bundle.photometry(light.ies)
            if light.kind == "emitter" and light.shell_mesh is not None:
                bundle.shell_mesh(light.shell_mesh)
        state_version = state.version
    report = {
        "scene": bundle.scene.name,
        "materials": len(bundle.scene.materials),
        "surface_triangles": bundle.surface.n_faces,
        "cg_triangles": 0 if bundle.cg is None else bundle.cg.n_faces,
        "baked_lights": len(bundle.scene.baked_lights),
        "rigs": [r.name for r in bundle.scene.rigs],
        "state_version": state_version,
        "warnings": bundle.report,
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"{report['scene']}: ok ({report['surface_triangles']} surface and "
            f"{report['cg_triangles']} CG triangles, {report['materials']} materials)"
        )
        for w in bundle.report:
            print(f"warning: {w}")
    return 0
