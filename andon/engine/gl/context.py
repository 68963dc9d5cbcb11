"""The headless OpenGL context: made in one place, owned by one thread.

EGL through moderngl/glcontext: the NVIDIA driver where there is a GPU, Mesa's llvmpipe
where there is none (real OpenGL 4.5, not a mock). Every GL object of the engine is created
from this context on the thread that created it; `check_thread` guards that rule.

moderngl holds Python's global interpreter lock through every GL call, also while the
driver waits for the rasteriser (llvmpipe's threads, or the GPU) to finish what a draw or a
read-back depends on — most of a frame. The owner thread therefore waits with `wait()`
where the driver would: it releases the lock, so the other Python threads of the process
(the server's event loop, its sessions) run while a frame is rasterised.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any

REQUIRED_GL = 330


@functools.cache
def _gl_entry(
    backend: str, *names: str, argtypes: tuple[Any, ...] = ()
) -> Callable[..., None] | None:
    """The first of the GL entry points `names` (each taking `argtypes`, ctypes types) of
    the calling thread's current context, looked up through EGL (an entry point dispatches
    per thread, so one lookup serves every context) and called through ctypes, which
    releases the interpreter lock for the call; None where none can be."""
    if backend != "egl":
        return None
    try:
        egl = ctypes.CDLL(ctypes.util.find_library("EGL") or "libEGL.so.1")
        lookup = egl.eglGetProcAddress
    except (OSError, AttributeError):
        return None
    lookup.restype = ctypes.c_void_p
    lookup.argtypes = [ctypes.c_char_p]
    for name in names:
        address = lookup(name.encode())
        if address:
            return ctypes.CFUNCTYPE(None, *argtypes)(address)
    return None


class GlError(RuntimeError):
    """A GL failure: no context, a driver error, a shader that does not compile."""


@dataclass(frozen=True)
class GlInfo:
    """What the context is: vendor, renderer, version and the limits the engine uses."""

    vendor: str
    renderer: str
    version: str
    version_code: int
    software: bool
    max_texture_size: int
    max_texture_units: int
    max_color_attachments: int
    max_draw_buffers: int

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class GlContext:
    """A standalone EGL context owned by the thread that creates it.

    Use as a context manager, or call `release()` (safe twice). Objects made from `ctx` must
    be released by their owners before the context is.
    """

    def __init__(self, backend: str | None = None) -> None:
        import moderngl

        self._owner = threading.get_ident()
        backend = backend or os.environ.get("ANDON_GL_BACKEND", "egl")
        try:
            self.ctx = moderngl.create_standalone_context(
                require=REQUIRED_GL,
                backend=backend,  # type: ignore[arg-type]  # the stubs mistype it as a dict
            )
        except Exception as exc:  # glcontext raises bare Exceptions for a missing EGL/driver
            raise GlError(
                f"cannot create an OpenGL {REQUIRED_GL // 100}.{REQUIRED_GL % 100 // 10} context "
                f"through {backend}: {exc} (on Debian: apt-get install libegl1 libegl-mesa0 "
                f"libgl1 libgl1-mesa-dri)"
            ) from None
        self.ctx.gc_mode = "context_gc"
        self._finish = _gl_entry(backend, "glFinish")
        # OpenGL 4.5 core, or the extensions it came from; EGL returns addresses for names
        # a context lacks, so the version and extension list decide
        names = ["glTextureBarrier"] if self.ctx.version_code >= 450 else []
        if "GL_NV_texture_barrier" in self.ctx.extensions:
            names.append("glTextureBarrierNV")
        self._barrier = _gl_entry(backend, *names) if names else None
        # OpenGL 4.3 core or ARB_copy_image: texel copies between textures, as memory
        copy = self.ctx.version_code >= 430 or "GL_ARB_copy_image" in self.ctx.extensions
        uint, int_ = ctypes.c_uint, ctypes.c_int
        self._copy = (
            _gl_entry(
                backend,
                "glCopyImageSubData",
                argtypes=(uint, uint, int_, int_, int_, int_) * 2 + (int_, int_, int_),
            )
            if copy
            else None
        )
        # A framebuffer that outlives every engine: bound before an engine releases its own,
        # since moderngl re-binds the last framebuffer after creating one, and re-binding a
        # deleted one is GL_INVALID_OPERATION.
        self._park_target = self.ctx.renderbuffer((1, 1), 4)
        self._park = self.ctx.framebuffer([self._park_target])
        self._released = False

    def check_thread(self) -> None:
        """Raise GlError when called from a thread other than the owner."""
        if threading.get_ident() != self._owner:
            raise GlError("the GL context is used from a thread that does not own it")

    def wait(self) -> None:
        """Return when the GL has finished everything submitted so far, letting the other
        Python threads run meanwhile (moderngl's own `finish()` and every call the driver
        blocks in hold the interpreter lock). Owner thread only."""
        self.check_thread()
        if self._finish is not None:
            self._finish()
        else:
            self.ctx.finish()

    def copy_texture(
        self,
        source: Any,
        target: Any,
        x: int,
        y: int,
        rect: tuple[int, int, int, int] | None = None,
    ) -> bool:
        """Copy 2D texture `source` (a moderngl texture), all of it or its texels `rect`
        (x, y, width, height), into `target` at texel (x, y), as memory (OpenGL 4.3
        glCopyImageSubData; the formats must match). False, copying nothing, where the GL
        has no such copy. Owner thread only."""
        self.check_thread()
        if self._copy is None:
            return False
        sx, sy, w, h = rect or (0, 0, *source.size)
        texture_2d = 0x0DE1
        self._copy(
            source.glo, texture_2d, 0, sx, sy, 0, target.glo, texture_2d, 0, x, y, 0, w, h, 1
        )
        return True

    @property
    def has_texture_barrier(self) -> bool:
        """Whether `texture_barrier()` is the GL's own (OpenGL 4.5 or NV_texture_barrier)."""
        return self._barrier is not None

    def texture_barrier(self) -> None:
        """Make what was drawn so far visible to texture fetches of later draws, so that a
        draw may read the pixels of a texture it renders to, each once, in the fragment
        that writes it (OpenGL 4.5, 9.3.1). Without the GL's own barrier (a 3.3–4.4 driver
        without the NV extension, which the common ones have): waits for the GL to finish,
        enough for llvmpipe, which renders into a texture's own memory. Owner thread only."""
        self.check_thread()
        if self._barrier is not None:
            self._barrier()
        else:
            self.wait()

    @property
    def info(self) -> GlInfo:
        i = self.ctx.info
        renderer = str(i.get("GL_RENDERER", ""))
        return GlInfo(
            vendor=str(i.get("GL_VENDOR", "")),
            renderer=renderer,
            version=str(i.get("GL_VERSION", "")),
            version_code=int(self.ctx.version_code),
            software=any(s in renderer.lower() for s in ("llvmpipe", "softpipe", "swrast")),
            max_texture_size=int(i.get("GL_MAX_TEXTURE_SIZE", 0)),
            max_texture_units=int(self.ctx.max_texture_units),
            max_color_attachments=int(i.get("GL_MAX_COLOR_ATTACHMENTS", 0)),
            max_draw_buffers=int(i.get("GL_MAX_DRAW_BUFFERS", 0)),
        )

    def check_error(self, where: str) -> None:
        """Raise GlError if the driver reports an error."""
        err = self.ctx.error
        if err != "GL_NO_ERROR":
            raise GlError(f"{where}: {err}")

    def park(self) -> None:
        """Bind the context's own framebuffer (call before releasing framebuffers)."""
        self._park.use()

    def collect(self) -> None:
        """Free GL objects dropped since the last call (context_gc mode): once per frame."""
        # moderngl queues the handle of every collected wrapper, also of those released
        # explicitly before; those handles are already invalid and cannot be released again
        queue = self.ctx.objects
        live = [obj for obj in queue if hasattr(obj, "release")]
        queue.clear()
        queue.extend(live)
        self.ctx.gc()

    def release(self) -> None:
        if not self._released:
            self._released = True
            self._park.release()
            self._park_target.release()
            self.collect()
            self.ctx.release()

    def __enter__(self) -> GlContext:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.release()
