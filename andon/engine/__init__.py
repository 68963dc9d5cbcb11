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
    "Intrinsics": "geometry",
    "Pose": "geometry",
    "gl_projection": "geometry",
    "look_at": "geometry",
    "ndc_to_pixel": "geometry",
    "normalize_quaternion": "geometry",
    "photometric_frame": "geometry",
    "quaternion_from_euler_zyx": "geometry",
    "quaternion_to_matrix": "geometry",
    "matrix_to_quaternion": "geometry",
    "quaternion_multiply": "geometry",
    "slerp": "geometry",
    "Scene": "scene",
    "Material": "scene",
    "SurfacePart": "scene",
    "CgObject": "scene",
    "BakedLight": "scene",
    "AreaLight": "scene",
    "CameraRig": "scene",
    "CameraView": "scene",
    "CameraPath": "scene",
    "IntrinsicsSpec": "scene",
    "Placement": "scene",
    "RealLighting": "scene",
    "load_scene": "scene",
    "parse_scene": "scene",
    "save_scene": "scene",
    "scene_json_schema": "scene",
    "LightingState": "lighting",
    "PointLight": "lighting",
    "SpotLight": "lighting",
    "Emitter": "lighting",
    "BakedLightState": "lighting",
    "Glare": "lighting",
    "Light": "lighting",
    "MIN_LIGHT_RADIUS": "lighting",
    "load_lighting_state": "lighting",
    "parse_lighting_state": "lighting",
    "save_lighting_state": "lighting",
    "TriangleMesh": "meshes",
    "load_mesh": "meshes",
    "SceneBundle": "bundle",
    "Geometry": "bundle",
    "load_bundle": "bundle",
    "LinearResponse": "response",
    "PowerResponse": "response",
    "TableResponse": "response",
    "ResponseModel": "response",
    "RgbResponse": "response",
    "ResponseLut": "response",
    "ChannelFit": "fitting",
    "MaterialFit": "fitting",
    "FitOptions": "fitting",
    "fit_channel": "fitting",
    "fit_measurements": "fitting",
    "read_measurements_csv": "fitting",
    "Photometry": "photometry",
    "IesError": "photometry",
    "IntensityTable": "photometry",
    "load_ies": "photometry",
    "parse_ies": "photometry",
    "ReferenceRelighter": "reference",
    "View": "reference",
    "GBuffer": "reference",
    "RelitView": "reference",
    "Renderer": "renderer",
    "ReferenceRenderer": "renderer",
    "open_renderer": "renderer",
    "build_demo": "demo",
    "demo_state": "demo",
    "path_pose": "demo",
    "view_poses": "demo",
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
