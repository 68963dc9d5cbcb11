"""Shader sources: one `.glsl` file per program beside this module, stages behind
`#if defined VERTEX_SHADER` / `GEOMETRY_SHADER` / `FRAGMENT_SHADER`, `#include "file"` for
shared code, and `#define` variants chosen per scene. `#line` directives keep driver messages
pointing at the right file and line (file numbers are listed in the error)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from andon.engine.gl.context import GlError

SHADER_DIR = Path(__file__).with_name("shaders")
_INCLUDE = re.compile(r'^\s*#include\s+"([^"]+)"\s*$')
GLSL_VERSION = "#version 330 core"


def _expand(name: str, files: list[str], depth: int = 0) -> list[str]:
    if depth > 8:
        raise GlError(f"{name}: #include nested too deeply")
    path = SHADER_DIR / name
    if not path.is_file():
        raise GlError(f"shader file not found: {name}")
    if name not in files:
        files.append(name)
    index = files.index(name)
    out = [f"#line 1 {index}"]
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        m = _INCLUDE.match(line)
        if m:
            out.extend(_expand(m.group(1), files, depth + 1))
            out.append(f"#line {lineno + 1} {index}")
        else:
            out.append(line)
    return out


def source(name: str, stage: str, defines: dict[str, Any] | None = None) -> tuple[str, list[str]]:
    """The full source of one stage of `name` with `defines`; also the list of files whose
    index the `#line` directives use."""
    files: list[str] = []
    body = _expand(name, files)
    head = [GLSL_VERSION, f"#define {stage}_SHADER 1"]
    for key, value in sorted((defines or {}).items()):
        if value is True:
            head.append(f"#define {key} 1")
        elif value is not False and value is not None:
            head.append(f"#define {key} {value}")
    return "\n".join(head + body) + "\n", files


def has_stage(name: str, stage: str) -> bool:
    """Whether `name` (with its includes) has code for `stage`."""
    return any(f"defined {stage}_SHADER" in line for line in _expand(name, []))


def build_program(ctx: Any, name: str, defines: dict[str, Any] | None = None) -> Any:
    """Compile and link `name` with `defines`; GlError names the files on failure."""
    stages: dict[str, str] = {}
    files: list[str] = []
    for stage, kw in (
        ("VERTEX", "vertex_shader"),
        ("GEOMETRY", "geometry_shader"),
        ("FRAGMENT", "fragment_shader"),
    ):
        if has_stage(name, stage):
            stages[kw], files = source(name, stage, defines)
    try:
        return ctx.program(**stages)
    except Exception as exc:  # moderngl raises a plain Error with the driver log
        listing = ", ".join(f"{i} = {f}" for i, f in enumerate(files))
        raise GlError(f"{name} {defines or {}}: {exc}\n(files: {listing})") from None


def members(prog: Any) -> frozenset[str]:
    """The names of `prog`'s uniforms, blocks and attributes, found once per program: the
    `in` test on a moderngl program walks all of them every time (thousands a frame)."""
    if not isinstance(prog.extra, frozenset):
        prog.extra = frozenset(prog)
    return prog.extra
