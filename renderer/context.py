"""The headless OpenGL context.

The renderer draws offscreen through EGL, so it needs no X server or
window: ``moderngl.create_context(standalone=True, backend="egl")``. On a
machine without a GPU, Mesa's llvmpipe rasteriser provides OpenGL 4.5 on
the CPU. When no EGL/GL library is installed, moderngl fails with a loader
message that does not say what to do; :func:`create_context` turns every
such failure into one :class:`RendererUnavailable` that names the Debian
packages to install, so the service can log it once and carry on without a
renderer.

moderngl exposes ``glFinish`` but not ``glFlush``. On llvmpipe the
difference matters: a flush hands the commands recorded so far to the
rasteriser threads *without waiting*, so the main thread can go on
transforming and binning the next part of a mesh while the first part is
being rasterised. :func:`gl_flush` reaches ``glFlush`` through the GL
dispatch library (libglvnd's ``libOpenGL``/``libGL``), which routes it to
the context current on the calling thread, EGL or GLX alike. Where no such
library can be loaded it is a no-op: a flush never changes what is drawn.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable

import moderngl
from facestream.renderer.errors import RendererError, RendererUnavailable

__all__ = [
    "RendererUnavailable",
    "RendererError",
    "create_context",
    "gl_flush",
    "REQUIRED_GL_VERSION",
    "GL_PACKAGES",
]

REQUIRED_GL_VERSION = 430  # compute shaders and storage buffers (GPU-side blending)
GL_PACKAGES = "libegl1 libgl1 libgl1-mesa-dri"


def create_context() -> moderngl.Context:
    """Create a standalone headless OpenGL context on EGL.

    Returns
    -------
    moderngl.Context
        The caller owns it and releases it (``ctx.release()``).

    Raises
    ------
    RendererUnavailable
        When EGL or OpenGL is missing or too old; the message names the
        Debian packages to install (``libegl1 libgl1 libgl1-mesa-dri``).
    """
    try:
        ctx = moderngl.create_context(
            standalone=True, backend="egl", require=REQUIRED_GL_VERSION  # type: ignore[arg-type]
        )
    except Exception as exc:  # moderngl/glcontext raise bare Exception subclasses
        raise RendererUnavailable(
            f"no headless OpenGL {REQUIRED_GL_VERSION // 100}.{REQUIRED_GL_VERSION % 100 // 10} "
            f"context on EGL ({exc}). On Debian/Ubuntu install: "
            f"apt-get install {GL_PACKAGES}"
        ) from exc
    return ctx


def _load_gl_flush() -> Callable[[], None]:
    for name in ("libOpenGL.so.0", "libGL.so.1", "libGL.so"):
        try:
            flush: Callable[[], None] = ctypes.CDLL(name).glFlush
        except (OSError, AttributeError):
            continue
        flush.restype = None  # type: ignore[attr-defined]
        flush.argtypes = []  # type: ignore[attr-defined]
        return flush
    return lambda: None


_GL_FLUSH: Callable[[], None] | None = None


def gl_flush() -> None:
    """Issue ``glFlush`` on the context current on this thread (no wait).

    Submits the queued commands to the implementation's workers and returns
    at once; a no-op where no GL dispatch library is found. Correctness never
    depends on it, only the overlap of CPU stages on software rasterisers.
    """
    global _GL_FLUSH
    if _GL_FLUSH is None:
        _GL_FLUSH = _load_gl_flush()
    _GL_FLUSH()
