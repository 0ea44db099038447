"""``facestream render``: animate the dense face driven by the selected markers only.

As the paper animates held-out sentences 31-50 by driving only the selected
markers, this command renders the model's dense mesh (``rest + W d``) frame
by frame into an MP4 (or a folder of PNGs). With ``--side-by-side`` the
ground truth stands to its right: the same surface driven by all recorded
markers (``rest + W_all d_all``, see :func:`facestream.calibration.mesh.all_marker_weights`);
``--heatmap`` colours the model's face by its distance to that ground truth.

Inputs
    * one sentence file (``.c3d``/``.trc``), loaded through
      :mod:`facestream.calibration.recordings` in head coordinates;
    * a session folder: its sentences ``--sentences`` (default 31-50, clipped
      to what the folder holds, 1-based positions in the sorted file list);
    * a replay log (``.log``): payloads decoded through :mod:`protocol`
      (serial, UDP or OSC framing), then head motion removed and occlusions
      filled by :class:`facestream.service.pipeline.FramePipeline`, as the live service
      does. A log carries only what the device streamed, usually the
      selected markers, so ``--side-by-side`` needs a log with every marker.

Sentence files go through the shared loader options (``--label-map``,
``--max-gap-ms``, ``--no-resample``, ``--layout``, ``--head-markers``; see
``docs/loading.md``). Their head motion is removed like ``calibrate`` does:
on the model's head markers (or ``--head-markers``), for files that need it;
``--head-markers none`` turns that off. A replay log is aligned by the
pipeline on the model's head markers instead.

Output: ``--out NAME.mp4`` is a video; a path without a suffix,
or one ending in ``/``, is a folder of PNG frames; any other suffix is
refused. An existing video, or a folder that holds an earlier render's
frames, is refused unless ``--force`` is given (the earlier frames are then
removed first, so none is left beyond the new last one). Side by side, each
panel is labelled ("model: k selected markers", "ground truth: all n"), drawn
into the frame with Pillow.

Frames are decimated from the data rate to ``--fps`` (default 30). A model
without a stored mesh gets the default surface built on the fly.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from facestream.calibration.kabsch import KabschError, fit_rigid
from facestream.calibration.matrix import parse_sentence_range
from facestream.calibration.model_file import RegionModelFile, load_model
from facestream.protocol.errors import ProtocolError
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import decode_packet
from facestream.protocol.osc import decode_osc_input
from facestream.protocol.replay_log import LogHeader
from facestream.protocol.stream import StreamDecoder
from facestream.renderer.cameras import CAMERAS
from facestream.service.commands._conventions import (
    CommandError,
    float_above,
    int_in_range,
    plain_text,
    progress_bar,
    refuse_overwrite,
)
from facestream.service.commands._loader_options import (
    MODEL_RATE_HZ,
    add_loader_arguments,
    loader_options,
)
from facestream.service.logfile import annotation_span, iter_log, read_log
from facestream.service.pipeline import FramePipeline
from facestream.service.results import hold_untracked
from numpy.typing import NDArray

if TYPE_CHECKING:
    from facestream.calibration.recordings import Recording

__all__ = [
    "RenderCommandError",
    "check_out_path",
    "clips_from_log",
    "label_panel",
    "load_clips",
    "register",
    "run",
]

DEFAULT_SENTENCES = "31-50"
LOG_SUFFIXES = (".log",)
VIDEO_SUFFIXES = (".mp4",)


class RenderCommandError(CommandError, ValueError):
    """Bad arguments or input for ``facestream render`` (exit code 1)."""


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "render",
        help="render the dense face driven by the selected markers (MP4 or PNG frames)",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--model", required=True, help="model file from 'facestream calibrate'")
    p.add_argument("--input", required=True, help="SENTENCE.c3d | SESSION_FOLDER | REPLAY.log")
    p.add_argument("--out", required=True,
                   help="anim.mp4, or a folder (no suffix, or a trailing /) "
                        "for PNG frames")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing video, or replace the frames of an earlier "
                        "render in the folder")
    p.add_argument("--side-by-side", action="store_true",
                   help="put the ground truth (all recorded markers) to the right")
    p.add_argument("--heatmap", action="store_true",
                   help="colour the model's face by its error against the ground truth (mm)")
    p.add_argument("--heatmap-range", type=float_above(0.0), default=3.0, metavar="MM",
                   help="error shown at the top of the heat-map colours (default 3 mm)")
    p.add_argument("--markers", action="store_true", help="draw the selected markers as dots")
    p.add_argument("--camera", default="front", choices=list(CAMERAS),
                   help=f"view of the face: {', '.join(CAMERAS)} (default front)")
    p.add_argument("--size", type=int_in_range(16, 4096), default=512,
                   help="height and width of each view, 16..4096 px (default 512)")
    p.add_argument("--sentences", default=None,
                   help=f"sentences of a folder, e.g. 31-50 or 1,3,5 (default {DEFAULT_SENTENCES})")
    p.add_argument("--fps", type=float_above(0.0), default=30.0,
                   help="frame rate of the output (default 30)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--annotation", metavar="TEXT",
                   help="a replay log: render only the span from the annotation TEXT to the "
                   "next one, e.g. 'trial 12'")
    add_loader_arguments(
        p, rest_frames=False,
        layout_help="layout CSV; must match the model's layout (default: the model's)",
    )
    p.set_defaults(func=run)


def check_out_path(text: str) -> str:
    """``"video"`` (.mp4) or ``"frames"`` (a folder) for ``--out``.

    Raises
    ------
    RenderCommandError
        Any other suffix, or a file where a folder is meant.
    """
    p = Path(text)
    suffix = p.suffix.lower()
    if text.endswith(("/", "\\")) or not suffix:
        if p.exists() and not p.is_dir():
            raise RenderCommandError(f"--out {text}: exists and is not a folder for PNG frames")
        return "frames"
    if suffix in VIDEO_SUFFIXES:
        return "video"
    raise RenderCommandError(
        f"--out {text}: unsupported suffix {p.suffix!r}; use .mp4 for a video, or a "
        "folder path (no suffix, or ending in /) for PNG frames"
    )


def _earlier_frames(text: str) -> list[Path]:
    """The PNG frames an earlier render left in the ``--out`` folder (none for a video)."""
    folder = Path(text)
    if check_out_path(text) != "frames" or not folder.is_dir():
        return []
    return sorted(folder.glob("frame_*.png"))


def label_panel(image: NDArray[np.uint8], text: str) -> NDArray[np.uint8]:
    """Draw ``text`` in the top-left corner of an RGB(A) frame (Pillow, not GL).

    Parameters
    ----------
    image : ndarray of uint8, shape (height, width, 3 or 4)
    text : str

    Returns
    -------
    ndarray of uint8, same shape
        A labelled copy: white text on a dark box, sized to the frame height.
    """
    # Lazy: Pillow costs ~30 ms of imports that only side-by-side rendering needs.
    from PIL import Image, ImageDraw, ImageFont

    arr = np.ascontiguousarray(image)
    pil = Image.fromarray(arr)
    draw = ImageDraw.Draw(pil)
    draw.fontmode = "1"  # crisp, no anti-aliasing: survives video compression better
    size = max(10, arr.shape[0] // 28)
    try:
        font: Any = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        font = ImageFont.load_default()
    pad = max(2, size // 3)
    box = draw.textbbox((pad, pad), text, font=font)
    fill = (0, 0, 0, 255) if arr.shape[2] == 4 else (0, 0, 0)
    ink = (255, 255, 255, 255) if arr.shape[2] == 4 else (255, 255, 255)
    draw.rectangle((box[0] - pad, box[1] - pad, box[2] + pad, box[3] + pad), fill=fill)
    draw.text((pad, pad), text, font=font, fill=ink)
    return np.asarray(pil, dtype=np.uint8)


def run(args: argparse.Namespace) -> int:
    # Optional: moderngl and the EGL libraries are needed only once there is something to draw.
    from facestream.renderer.context import create_context
    from facestream.renderer.face import FaceRenderer
    from facestream.renderer.region_view import model_mesh
    from facestream.renderer.video import open_writer

    kind = check_out_path(args.out)
    earlier = _earlier_frames(args.out)
    refuse_overwrite(
        [args.out] if kind == "video" else earlier, force=args.force, error=RenderCommandError
    )
    model = load_model(args.model)
    selected = np.asarray(model.layout.indices_of_ids(list(model.selected_ids)), dtype=np.intp)
    mesh = model_mesh(model)
    needs_truth = bool(args.side_by_side or args.heatmap)
    clips, rate_hz = load_clips(args, model, selected, needs_truth)
    step = max(1, int(round(rate_hz / args.fps)))
    n_frames = sum((len(sel) + step - 1) // step for sel, _ in clips)
    if n_frames == 0:
        raise RenderCommandError(f"{args.input}: no frames to render")

    # Removed only now that the input is known good: a failed render keeps the earlier one.
    for path in earlier:
        path.unlink()
    size = (args.size, args.size)
    ctx = create_context()
    try:
        marker_cols = [int(i) for i in selected] if args.markers else None
        with (
            FaceRenderer(ctx, mesh, size=size, camera=args.camera, show_markers=args.markers,
                         marker_indices=marker_cols, heatmap_range_mm=args.heatmap_range) as face,
            open_writer(args.out, rate_hz / step) as writer,
        ):
            truth = None
            if args.side_by_side:
                truth = FaceRenderer(ctx, mesh, size=size, camera=args.camera,
                                     show_markers=args.markers, marker_indices=marker_cols)
            try:
                bar = progress_bar(n_frames, "render", quiet=args.quiet, unit="frame",
                                   min_total=50)
                for disp_sel, disp_all in clips:
                    for t in range(0, len(disp_sel), step):
                        ref = disp_all[t] if (args.heatmap and disp_all is not None) else None
                        image = face.render(disp_sel[t], reference_disp_all_mm=ref)
                        if truth is not None and disp_all is not None:
                            right = truth.render_all_markers(disp_all[t])
                            image = np.concatenate([
                                label_panel(image, f"model: {len(selected)} selected markers"),
                                label_panel(right,
                                            f"ground truth: all {model.layout.n_markers}"),
                            ], axis=1)
                        writer.write(image)
                        bar.update(1)
                bar.close()
            finally:
                if truth is not None:
                    truth.release()
            written = writer.frames_written
    finally:
        ctx.release()
    print(f"wrote {written} frames ({rate_hz / step:.4g} fps) to {args.out}")
    return 0


Clip = tuple[NDArray[np.float64], "NDArray[np.float64] | None"]


def load_clips(
    args: argparse.Namespace, model: RegionModelFile, selected: NDArray[np.intp], needs_truth: bool
) -> tuple[list[Clip], float]:
    """Per clip: selected displacements (T, k, 3) and all-marker ones (T, n, 3) or None.

    The input readers of ``render``, shared with ``export-gltf``: a session
    folder, a sentence file or a replay log (``--annotation`` cuts a log).
    """
    path = Path(args.input)
    if not path.exists():
        raise RenderCommandError(f"--input {path}: no such file or folder")
    if path.is_file() and path.suffix.lower() in LOG_SUFFIXES:
        if args.sentences:
            raise RenderCommandError("--sentences applies to a session folder, not a replay log")
        return clips_from_log(path, model, needs_truth, getattr(args, "annotation", None))
    if getattr(args, "annotation", None):
        raise RenderCommandError("--annotation applies to a replay log (annotations recorded)")
    recordings = _load_recordings(path, model, args.sentences, _load_kwargs(args, model))
    rest = np.asarray(model.rest_positions_mm, dtype=np.float64)
    clips: list[Clip] = []
    rates = {float(r.rate_hz) for r in recordings}
    if len(rates) > 1:
        raise RenderCommandError(f"{path}: sentences have different rates {sorted(rates)} Hz")
    for rec in recordings:
        disp_all = _hold_gaps(np.asarray(rec.positions_mm, dtype=np.float64) - rest)
        clips.append((np.ascontiguousarray(disp_all[:, selected]), disp_all))
    return clips, rates.pop()


def _load_kwargs(args: argparse.Namespace, model: RegionModelFile) -> dict[str, Any]:
    """Loader keyword arguments; default head markers are the model's."""
    layout = model.layout
    heads = tuple(layout.names[i] for i in layout.indices_of_ids(list(model.head_marker_ids)))
    opts = loader_options(args, layout, default_head_markers=heads,
                          rate_hz=float(getattr(model, "rate_hz", MODEL_RATE_HZ)))
    return opts.load_kwargs()


def _load_recordings(
    path: Path, model: RegionModelFile, sentences: str | None, load_kw: dict[str, Any] | None = None
) -> list[Recording]:
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import load_recording, load_session

    if path.is_file():
        if sentences:
            raise RenderCommandError(
                "--sentences applies to a session folder, not one sentence file"
            )
        return [load_recording(path, model.layout, **(load_kw or {}))]
    recs = list(load_session(path, model.layout, **(load_kw or {})))
    if not recs:
        raise RenderCommandError(f"{path}: no sentence files in the folder")
    if sentences is None:  # the default range, clipped to what the folder holds
        wanted = [i for i in parse_sentence_range(DEFAULT_SENTENCES) if i <= len(recs)]
        wanted = wanted or [len(recs)]
    else:
        wanted = list(parse_sentence_range(sentences, n_sentences=len(recs)))
    return [recs[i - 1] for i in wanted]


def _hold_gaps(disp: NDArray[np.float64]) -> NDArray[np.float64]:
    """Fill NaN (occluded) samples with the marker's last value, else 0 (rest)."""
    out = disp.copy()
    bad: NDArray[np.bool_] = np.asarray(np.isnan(out).any(axis=2))
    if not bad.any():
        return out
    for m in np.flatnonzero(bad.any(axis=0)):
        last = np.zeros(3)
        for t in range(out.shape[0]):
            if bad[t, m]:
                out[t, m] = last
            else:
                last = out[t, m]
    return out


def _log_frames(
    path: Path, span_us: tuple[int, int | None] | None = None
) -> tuple[LogHeader, Iterator[MarkerFrame]]:
    """The header and the MarkerFrames of a replay log, through protocol's decoders.

    ``span_us`` keeps the records received in ``[start, end)`` (an annotation's span).
    """
    events = iter_log(path)
    start_us, end_us = span_us if span_us is not None else (0, None)
    header = next(events)
    if not isinstance(header, LogHeader):
        raise RenderCommandError(f"{path}: not a replay log")

    def frames() -> Iterator[MarkerFrame]:
        decoder = StreamDecoder() if header.framing == "serial" else None
        for rec in events:
            if isinstance(rec, LogHeader):
                continue
            if rec.receive_time_us < start_us:
                continue
            if end_us is not None and rec.receive_time_us >= end_us:
                break
            payload = bytes(rec.payload)
            if decoder is not None:
                decoder.feed(payload)
                for ev in decoder.events():
                    if isinstance(ev, MarkerFrame):
                        yield ev
            elif header.framing == "udp":
                try:
                    yield decode_packet(payload)
                except ProtocolError:
                    continue  # a damaged datagram: the service skips it too
            else:
                try:
                    # A bare message carries no time of its own: use the receive time.
                    yield decode_osc_input(payload, receive_time_us=rec.receive_time_us)
                except ProtocolError:
                    continue

    return header, frames()


def clips_from_log(
    path: Path, model: RegionModelFile, needs_truth: bool, annotation: str | None = None
) -> tuple[list[Clip], float]:
    span = None
    if annotation:
        span = annotation_span(read_log(path).annotations, annotation, what=str(path))
    header, frames = _log_frames(path, span)
    pipe = FramePipeline(model, compute_mesh=False)
    layout = model.layout
    col_of = {int(i): j for j, i in enumerate(layout.ids)}
    sel_rows: list[NDArray[np.float64]] = []
    sel_flags: list[int] = []
    all_rows: list[NDArray[np.float64]] = []
    rest = np.asarray(model.rest_positions_mm, dtype=np.float64)
    for frame in frames:
        batch = pipe.process_frame(frame)  # a batch of one, valid until the next call
        sel_rows.append(batch.disp_selected_mm[0].copy())
        sel_flags.append(int(batch.flags[0]))
        if needs_truth:
            cols = [col_of.get(int(i)) for i in frame.marker_ids]
            present = {c for c in cols if c is not None}
            if len(present) < layout.n_markers:
                raise RenderCommandError(
                    f"{path}: frame {frame.frame_number} carries {len(present)} of the "
                    f"{layout.n_markers} layout markers; --side-by-side/--heatmap need every "
                    "marker (render the C3D sentence instead)"
                )
            pos = np.full((layout.n_markers, 3), np.nan)
            for c, p in zip(cols, frame.positions_mm, strict=True):
                if c is not None:
                    pos[c] = p
            all_rows.append(_head_correct(pos, model, rest) - rest)
    if not sel_rows:
        raise RenderCommandError(f"{path}: the log holds no decodable marker frames")
    disp_all = _hold_gaps(np.stack(all_rows)) if needs_truth else None
    # A head-lost frame's markers are in the lab's coordinates, not the head's;
    # it and a held frame show the last tracked face, as serve's avatar outputs do.
    sel = hold_untracked(
        np.stack(sel_rows), np.array(sel_flags, dtype=np.int64), np.zeros_like(sel_rows[0])
    )
    return [(sel, disp_all)], float(header.rate_hz)


def _head_correct(
    pos: NDArray[np.float64], model: RegionModelFile, rest: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Map a frame into head coordinates with the model's head reference markers."""
    head_ids = list(model.head_marker_ids or ())
    if len(head_ids) < 3:
        return pos
    cols = model.layout.indices_of_ids(head_ids)
    ok = [c for c in cols if np.all(np.isfinite(pos[c]))]
    if len(ok) < 3:
        return pos
    try:
        tf = fit_rigid(pos[ok], rest[ok])
    except KabschError:
        return pos  # degenerate (collinear) head markers in this frame: leave it as recorded
    return np.asarray(tf.apply(pos))
