"""The renderer's errors, importable without OpenGL.

They live apart from :mod:`facestream.renderer.context` so that code which
only reports renderer failures (the command line's error rule, a camera
name check) does not load moderngl.
"""

from __future__ import annotations

__all__ = ["RendererError", "RendererUnavailable"]


class RendererError(RuntimeError):
    """The renderer was used wrongly or a GL call failed (shapes, sizes, released objects)."""


class RendererUnavailable(RendererError):
    """No headless OpenGL 4.3+ context can be created on this machine."""
