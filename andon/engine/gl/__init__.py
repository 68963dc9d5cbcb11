"""The moderngl relighting pipeline: one context, one owner thread, passes as classes and
shaders as `.glsl` files beside this package."""

from andon.engine.gl.context import GlContext, GlError, GlInfo
from andon.engine.gl.engine import FrameStats, GlEngine, GlRenderer
from andon.engine.gl.scene_gpu import GpuSettings

__all__ = ["FrameStats", "GlContext", "GlEngine", "GlError", "GlInfo", "GlRenderer", "GpuSettings"]
