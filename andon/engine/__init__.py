"""The relighting library: scene format, illuminance-RGB models, photometry, geometry,
the float64 reference relighter and the demo scene. No web imports.

Public names are re-exported here lazily (PEP 562), so that importing one light module
(say, the IES parser for `andon ies`) does not import the GL pipeline or trimesh.
"""

from __future__ import annotations

import importlib
from typing import Any

# public name -> submodule of andon.engine that defines it
_EXPORTS: dict[str, str] = {
    "InputError": "errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'andon.engine' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"andon.engine.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
