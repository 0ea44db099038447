"""Frame sinks: MP4 files, PNG-frame folders and in-memory arrays.

:func:`open_writer` picks the sink from the path: ``*.mp4`` is encoded with
H.264 through imageio-ffmpeg (whose wheel ships an ffmpeg binary, so no
system ffmpeg is needed); any other path is a folder that receives
``frame_000000.png``, ``frame_000001.png``... Every writer takes RGB
``uint8`` arrays of shape (h, w, 3), exactly what
:meth:`facestream.renderer.face.FaceRenderer.render` returns, and is a context manager
that closes (flushes the encoder) on exit. :class:`ArrayWriter` keeps the
frames in memory: the raw RGB arrays the service's render sink hands on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol

import imageio.v2 as imageio
import numpy as np
from facestream.renderer.errors import RendererError
from numpy.typing import NDArray

__all__ = ["FrameWriter", "Mp4Writer", "PngFolderWriter", "ArrayWriter", "open_writer"]


class FrameWriter(Protocol):
    """What every sink offers."""

    frames_written: int

    def write(self, frame: NDArray[np.uint8]) -> None: ...

    def close(self) -> None: ...


def _check_frame(frame: NDArray[Any], shape: tuple[int, ...] | None) -> NDArray[np.uint8]:
    f = np.asarray(frame)
    if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
        raise RendererError(f"a frame must be a (h, w, 3) uint8 array, got {f.shape} {f.dtype}")
    if shape is not None and f.shape != shape:
        raise RendererError(f"frame size changed from {shape} to {f.shape} within one video")
    return f


class _Base:
    def __init__(self) -> None:
        self.frames_written = 0
        self._shape: tuple[int, ...] | None = None
        self._closed = False

    def _accept(self, frame: NDArray[Any]) -> NDArray[np.uint8]:
        if self._closed:
            raise RendererError("the writer is closed")
        f = _check_frame(frame, self._shape)
        self._shape = f.shape
        return f

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Mp4Writer(_Base):
    """H.264 MP4 through imageio-ffmpeg.

    Parameters
    ----------
    path : Path
    fps : float
        Frames per second of the video.
    quality : float, optional
        imageio's 0-10 quality scale (8 is visually lossless for faces).
    """

    def __init__(self, path: Path, fps: float, *, quality: float = 8.0) -> None:
        super().__init__()
        self.path = path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # macro_block_size=1 keeps odd sizes as they are instead of resizing them.
            self._writer = imageio.get_writer(
                str(path), fps=float(fps), codec="libx264", quality=quality,
                macro_block_size=1, pixelformat="yuv420p",
            )
        except Exception as exc:
            raise RendererError(f"{path}: cannot open an MP4 writer: {exc}") from exc

    def write(self, frame: NDArray[np.uint8]) -> None:
        f = self._accept(frame)
        if f.shape[0] % 2 or f.shape[1] % 2:
            # yuv420p needs even sizes; pad by one row/column of the edge colour.
            f = np.pad(f, ((0, f.shape[0] % 2), (0, f.shape[1] % 2), (0, 0)), mode="edge")
        self._writer.append_data(f)
        self.frames_written += 1

    def close(self) -> None:
        if not self._closed:
            self._writer.close()
        super().close()


class PngFolderWriter(_Base):
    """One PNG per frame, ``frame_000000.png`` upward, in a folder."""

    def __init__(self, folder: Path) -> None:
        super().__init__()
        self.folder = folder
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RendererError(
                f"{folder}: cannot create the frame folder: {exc.strerror}"
            ) from None

    def write(self, frame: NDArray[np.uint8]) -> None:
        f = self._accept(frame)
        imageio.imwrite(self.folder / f"frame_{self.frames_written:06d}.png", f)
        self.frames_written += 1


class ArrayWriter(_Base):
    """Keeps copies of the frames in ``frames`` (raw RGB arrays)."""

    def __init__(self) -> None:
        super().__init__()
        self.frames: list[NDArray[np.uint8]] = []

    def write(self, frame: NDArray[np.uint8]) -> None:
        self.frames.append(self._accept(frame).copy())
        self.frames_written += 1


def open_writer(path: str | Path, fps: float) -> Mp4Writer | PngFolderWriter:
    """Open a frame sink for ``path``.

    Parameters
    ----------
    path : str or Path
        ``*.mp4`` for a video; anything else is a folder of PNG frames.
    fps : float
        Frame rate of the video (stored in the MP4; ignored for PNGs).

    Returns
    -------
    Mp4Writer or PngFolderWriter

    Raises
    ------
    RendererError
        For a non-positive rate or a path that cannot be written.
    """
    if not fps > 0:
        raise RendererError(f"fps must be positive, got {fps}")
    p = Path(path)
    if p.suffix.lower() == ".mp4":
        return Mp4Writer(p, fps)
    if p.exists() and not p.is_dir():
        raise RendererError(f"{p}: not an .mp4 path and not a folder for PNG frames")
    return PngFolderWriter(p)
