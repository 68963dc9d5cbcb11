"""The HMD-side client: capture, calibration and undistortion, trackers, streaming.

Public names are re-exported lazily (PEP 562) so that `andon tracker` does not import
OpenCV and `andon calibrate` does not import pyserial.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    **{
        n: "capture"
        for n in (
            "Frame",
            "StereoFrame",
            "FrameSource",
            "CameraSource",
            "VideoFileSource",
            "ImageFolderSource",
            "CallableSource",
            "SyntheticSource",
            "SideBySideSource",
            "StereoCapture",
            "CaptureError",
            "EndOfStream",
        )
    },
    **{
        n: "calibration"
        for n in (
            "CameraCalibration",
            "StereoCalibration",
            "CalibrationError",
            "find_corners",
            "calibrate_mono",
            "calibrate_stereo",
            "save_calibration",
            "load_calibration",
            "Undistorter",
        )
    },
    **{
        n: "fastrak"
        for n in ("FastrakConfig", "FastrakTracker", "FastrakDisconnected", "FastrakTimeout")
    },
    **{n: "fastrak_records" for n in ("FastrakRecord", "FastrakError", "parse_record")},
    "FastrakSimulator": "fastrak_sim",
    **{
        n: "tracking"
        for n in (
            "PoseSource",
            "StaticPoseSource",
            "ReplayPoseSource",
            "FastrakPoseSource",
            "TrackerCalibration",
            "TrackingError",
            "interpolate_pose",
        )
    },
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'andon.client' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"andon.client.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
