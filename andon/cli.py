"""The `andon` command.

Each subcommand lives in its own module under `andon.commands` with two functions,
`configure(parser)` and `run(args) -> int`. Only the chosen subcommand's module is imported,
so `andon ies` never pulls in the GL engine or the web server.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from andon.engine.errors import InputError

# name -> (module under andon.commands, one-line help). Kept here, import-free, so that
# `andon --help` lists every subcommand without importing any of them.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("demo", "render the embedded demo scene's camera path (reference relighter)"),
    "ies": ("ies", "parse an IES LM-63 photometric file and summarise it"),
    "fit-material": ("fit_material", "fit illuminance-RGB models from lux/RGB measurements"),
    "scene": ("scene", "validate a scene or lighting state, export the JSON Schema"),
    "render": ("render", "render one view of a scene with the float64 reference"),
    "calibrate": ("calibrate", "calibrate a mono or stereo camera from chessboard images"),
    "tracker": ("tracker", "read a Polhemus Fastrak and print its records"),
    "serve": ("serve", "run the relighting service"),
    "client": ("client", "stream stereo frames and poses to the service, show the relit frames"),
    "gl-info": ("gl_info", "report the OpenGL context the engine gets (renderer, limits)"),
    "bench": ("bench", "speed against error of the engine's settings, with baselines"),
    "bake": ("bake", "bake area lights into lightmaps with Radiance"),
    "truth": ("truth", "render one view in Radiance as ground truth beside the real-time result"),
}


class CommandError(Exception):
    """A failure the user can act on; printed without a traceback, exit code 2."""


def _parser_for(name: str | None) -> tuple[argparse.ArgumentParser, object | None]:
    parser = argparse.ArgumentParser(prog="andon", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    module = None
    for cmd, (mod_name, help_text) in SUBCOMMANDS.items():
        p = sub.add_parser(cmd, help=help_text, description=help_text)
        if cmd == name:
            module = importlib.import_module(f"andon.commands.{mod_name}")
            module.configure(p)
    return parser, module


def main(argv: Sequence[str] | None = None) -> int:
    """Run the `andon` command line; returns the process exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    name = next((a for a in args_list if not a.startswith("-")), None)
    if name not in SUBCOMMANDS:
        name = None
    parser, module = _parser_for(name)
    args = parser.parse_args(args_list)
    if module is None:
        parser.print_help()
        return 0 if not args_list or args_list[0] in ("-h", "--help") else 2
    try:
        return int(module.run(args))  # type: ignore[attr-defined]
    except (CommandError, InputError) as exc:
        print(f"andon {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"andon {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
