"""Lint, types and the package boundaries of DESIGN.md §2, as part of the suite."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "andon"

# DESIGN.md §2: the engine imports no web code; the server never touches GL; the client
# neither GL nor the web server.
WEB = {"fastapi", "starlette", "uvicorn", "websockets", "httpx", "andon.server"}
GL = {"moderngl", "glcontext", "andon.engine.gl"}
FORBIDDEN = {
    "engine": WEB | {"andon.client"},
    "server": GL,
    "client": GL | {"fastapi", "starlette", "uvicorn", "andon.server"},
}


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True, timeout=600
    )


def test_ruff_lint_is_clean() -> None:
    result = _run("ruff", "check", "andon", "tests")
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_format_is_clean() -> None:
    result = _run("ruff", "format", "--check", "andon", "tests")
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.slow
def test_mypy_passes_on_the_package() -> None:
    result = _run("mypy", "--no-incremental")
    assert result.returncode == 0, result.stdout + result.stderr


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def _violations(package: str) -> list[str]:
    bad = []
    for path in sorted((PACKAGE / package).rglob("*.py")):
        for name in _imports(path):
            for forbidden in FORBIDDEN[package]:
                if name == forbidden or name.startswith(forbidden + "."):
                    bad.append(f"{path.relative_to(ROOT)} imports {name}")
    return bad


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_boundaries(package: str) -> None:
    assert (PACKAGE / package / "__init__.py").is_file()
    assert _violations(package) == []


def test_boundary_check_catches_a_forbidden_import(tmp_path: Path) -> None:
    bad = tmp_path / "x.py"
    bad.write_text("import fastapi\nfrom moderngl import Context\n")
    assert _imports(bad) == {"fastapi", "moderngl"}


_PROBE = """
import json, sys
from andon.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:  # argparse exits after --help
    code = exc.code
heavy = ["moderngl", "fastapi", "starlette", "uvicorn", "trimesh", "cv2", "embreex", "scipy"]
print(json.dumps({"code": code, "loaded": [m for m in heavy if m in sys.modules]}))
"""


def _probe(*argv: str) -> dict[str, object]:
    result = subprocess.run(
        [sys.executable, "-c", _PROBE, *argv], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    last = result.stdout.strip().splitlines()[-1]
    return dict(json.loads(last))


def test_cli_help_imports_no_subcommand() -> None:
    assert _probe("--help") == {"code": 0, "loaded": []}


def test_andon_ies_imports_neither_gl_nor_web_nor_meshes(shared_data: Path) -> None:
    ies = str(shared_data / "ies" / "renderpipeline_bollard.ies")
    assert _probe("ies", ies, "--json") == {"code": 0, "loaded": []}


def test_andon_fit_material_imports_neither_gl_nor_web(tmp_path: Path) -> None:
    csv = tmp_path / "m.csv"
    rows = ["material,lux,r,g,b"] + [f"wall,{e},{e * 2},{e * 2},{e * 2}" for e in range(5, 100, 5)]
    csv.write_text("\n".join(rows) + "\n")
    out = _probe("fit-material", str(csv), "--json")
    assert out["code"] == 0
    loaded = out["loaded"]
    assert isinstance(loaded, list)
    assert not {"moderngl", "fastapi", "uvicorn", "trimesh", "cv2"} & set(loaded)


@pytest.mark.parametrize("package", ["andon.engine", "andon.client", "andon.server"])
def test_every_public_name_resolves(package: str) -> None:
    import importlib

    module = importlib.import_module(package)
    assert module.__all__, f"{package} exports nothing"
    for name in module.__all__:
        assert getattr(module, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = module.nope
