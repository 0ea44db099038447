"""The headless OpenGL context.

The renderer draws offscreen through EGL, so it needs no X server or
window: ``moderngl.create_context(standalone=True, backend="egl")``. On a
machine without a GPU, Mesa's llvmpipe rasteriser provides OpenGL 4.5 on
the CPU. When no EGL/GL library is installed, moderngl fails with a loader
message that does not say what to do; :func:`create_context` turns every
such failure into one :class:`RendererUnavailable` that names the Debian
packages to install, so the service can log it once and carry on without a
renderer.
"""

from __future__ import annotations

import moderngl

__all__ = [
    "RendererUnavailable",
    "RendererError",
    "create_context",
    "REQUIRED_GL_VERSION",
    "GL_PACKAGES",
]

REQUIRED_GL_VERSION = 430  # compute shaders and storage buffers (GPU-side blending)
GL_PACKAGES = "libegl1 libgl1 libgl1-mesa-dri"


class RendererError(RuntimeError):
    """The renderer was used wrongly or a GL call failed (shapes, sizes, released objects)."""


class RendererUnavailable(RendererError):
    """No headless OpenGL 4.3+ context can be created on this machine."""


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
