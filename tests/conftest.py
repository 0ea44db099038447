"""Shared fixtures: paths of the repository and of the shared data beside it, and OpenGL."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    import moderngl

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO_ROOT.parent / "shared"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def vendor_c3d_dir() -> Path:
    """The real vendor C3D files (Vicon, Qualisys, Optotrak) in ../shared/data/c3d."""
    path = SHARED_DIR / "data" / "c3d"
    if not path.is_dir():
        pytest.skip(f"vendor C3D files not found at {path} (../shared beside the repo)")
    return path


# ---------------------------------------------------------------------- OpenGL
# One headless context for the whole session, and a per-test fixture that
# hands it out in a clean state and fails the test that leaves a GL error
# behind. Tests of code that makes its own context (the render command, the
# server's render sink) ask for gl_session only, to skip where EGL is missing.
# moderngl is imported inside the fixtures: without it only GL tests skip.


@pytest.fixture(scope="session")
def gl_session() -> Iterator[moderngl.Context]:
    """The session's headless OpenGL context; skips, with the reason, without EGL."""
    pytest.importorskip("moderngl", reason="moderngl is not installed")
    from facestream.renderer.context import RendererUnavailable, create_context

    try:
        ctx = create_context()
    except RendererUnavailable as exc:
        pytest.skip(f"no headless OpenGL (EGL) context: {exc}")
    yield ctx
    ctx.release()


@pytest.fixture
def gl_ctx(gl_session: moderngl.Context) -> Iterator[moderngl.Context]:
    """The session context with GL's default state; fails a test that leaves a GL error."""
    _reset_gl_state(gl_session)
    yield gl_session
    error = gl_session.error  # reading the flag also clears it
    _reset_gl_state(gl_session)
    assert error == "GL_NO_ERROR", f"the test left a GL error behind: {error}"


def _reset_gl_state(ctx: moderngl.Context) -> None:
    """Clear the error flag and undo the state the renderer changes."""
    import moderngl

    ctx.error  # noqa: B018 - reading the error flag clears it
    ctx.enable_only(moderngl.NOTHING)
    ctx.front_face = "ccw"
