"""`andon gl-info`: what OpenGL context this machine gives the engine."""

from __future__ import annotations

import argparse
import json


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print a JSON object")


def run(args: argparse.Namespace) -> int:
    from andon.engine.gl.context import GlContext, GlError

    try:
        with GlContext() as gl:
            info = gl.info.as_dict()
    except GlError as exc:
        from andon.cli import CommandError

        raise CommandError(str(exc)) from None
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        kind = "software (no GPU)" if info["software"] else "hardware"
        print(f"{info['renderer']} — OpenGL {info['version']} ({kind})")
        for key in (
            "vendor",
            "max_texture_size",
            "max_texture_units",
            "max_color_attachments",
            "max_draw_buffers",
        ):
            print(f"  {key}: {info[key]}")
    return 0
