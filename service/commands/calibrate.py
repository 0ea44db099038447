"""``facestream calibrate``: fit the region model and write the model file.

Loads the training sentences (files or folders), splits them into training
and held-out sentences (default 1-30 / 31-50, the paper's split, clipped to
shorter sessions), estimates the rest pose from the training sentences, fits
:class:`facestream.calibration.regions.KinematicRegions`, optionally builds the dense
mesh (``facestream.calibration.mesh``, imported only when asked for), and writes the
model file (``docs/model-format.md``) and a JSON report.

The helpers here (loading a session, splitting it, file provenance) are
shared with ``compare``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import json
import sys
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.atomic_file import atomic_write_bytes
from facestream.calibration.layout import Layout
from facestream.calibration.matrix import (
    DEFAULT_HELDOUT_RANGE,
    DEFAULT_TRAIN_RANGE,
    split_sentences,
)
from facestream.calibration.model_file import RegionModelFile, save_model
from facestream.calibration.recording_report import summarize_by_folder
from facestream.calibration.selection import METHODS
from facestream.service.commands._conventions import (
    CommandError,
    plain_text,
    progress_bar,
    refuse_overwrite,
)
from facestream.service.commands._loader_options import (
    add_loader_arguments,
    add_rate_argument,
    loader_options,
    native_rate_hz,
)
from facestream.service.commands._selection_options import (
    add_constraint_arguments,
    add_optimal_arguments,
    constraints_from_args,
    optimal_params,
)
from facestream.service.commands.calibrate_stream import sentence_groups, stream_training

import facestream

__all__ = [
    "file_provenance",
    "load_sentences",
    "register",
    "run",
    "split_recordings",
]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "calibrate",
        help="fit the independent-region model from training sentences",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("train", nargs="+", metavar="TRAIN", help="sentence files or session folders")
    p.add_argument("--k", type=int, default=10, help="number of selected markers (default 10)")
    p.add_argument("--method", choices=METHODS, default="cpqr", help="selector (default cpqr)")
    p.add_argument("--out", default="model.npz", help="model file to write (default model.npz)")
    p.add_argument("--json", dest="json_path", default=None, help="write the JSON report here")
    p.add_argument("--train", dest="train_range", default=None,
                   help=f"training sentence numbers (default {DEFAULT_TRAIN_RANGE})")
    p.add_argument("--heldout", dest="heldout_range", default=None,
                   help=f"held-out sentence numbers, or 'none' (default {DEFAULT_HELDOUT_RANGE})")
    p.add_argument("--k-rule", default="fixed",
                   help="fixed (use --k) | gap[:KMIN] (largest drop |R_kk|/|R_k+1,k+1| of the CPQR "
                        "diagonal for KMIN (default 2) <= k <= --max-k) | tolerance:MM "
                        "(smallest k with held-out RMS below MM)")
    p.add_argument("--max-k", type=int, default=None, help="largest k on the error curve")
    p.add_argument("--srrqr-f", type=float, default=2.0, help="strong RRQR parameter f (> 1)")
    p.add_argument("--exhaustive-objective", choices=("sigma", "residual"), default="sigma",
                   help="what --method exhaustive maximises/minimises: sigma_k (default) or "
                        "the residual")
    add_optimal_arguments(p)
    add_constraint_arguments(p)
    p.add_argument("--mesh", default="default", help="default | none | PATH to an OBJ/PLY mesh")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--stream", action="store_true",
                   help="load the sentences one file at a time in worker processes and keep "
                        "only A^T A (memory bounded by one file per worker, for corpora of "
                        "any size); each file is aligned and gap-filled on its own "
                        "(docs/calibration.md)")
    p.add_argument("--force", action="store_true",
                   help="overwrite an existing --out (and --json) file")
    add_loader_arguments(p)
    add_rate_argument(p)
    p.set_defaults(func=run)


# --------------------------------------------------------------------------- shared helpers


def load_sentences(paths: Sequence[str], layout: Layout, **kw: Any) -> list[Any]:
    """Load sentence recordings from files and/or folders, in a stable order."""
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import load_session

    # Each folder is a session (its own loader decisions); loose files are one more.
    recs = [r for group in sentence_groups(paths) for r in load_session(group, layout, **kw)]
    if not recs:
        raise CommandError(f"no sentence files found in {', '.join(paths)}")
    return recs


def split_recordings(
    recs: Sequence[Any], train: str | None, heldout: str | None
) -> tuple[list[Any], list[Any], tuple[int, ...], tuple[int, ...]]:
    """Split by sentence numbers (``--train`` / ``--heldout`` text).

    The defaults (1-30 / 31-50) are clipped to short sessions. A given
    ``--train`` with no ``--heldout`` keeps the default held-out range,
    clipped and minus the training sentences (none left: no held-out set).
    Empty text is an error, not "the default".
    """
    for opt, text in (("--train", train), ("--heldout", heldout)):
        if text is not None and not text.strip():
            raise CommandError(f"{opt} is empty; give sentence numbers such as 1-30")
    if heldout is not None and heldout.strip().lower() == "none":
        return split_sentences(recs, train or DEFAULT_TRAIN_RANGE, None, clip=train is None)
    if heldout is None and train is not None:
        tr, _, tr_nums, _ = split_sentences(recs, train, None)
        _, ho_all, _, ho_nums = split_sentences(
            recs, DEFAULT_TRAIN_RANGE, DEFAULT_HELDOUT_RANGE, clip=True
        )
        keep = [i for i, num in enumerate(ho_nums) if num not in tr_nums]
        return tr, [ho_all[i] for i in keep], tr_nums, tuple(ho_nums[i] for i in keep)
    clip = train is None and heldout is None
    return split_sentences(recs, train or DEFAULT_TRAIN_RANGE, heldout or DEFAULT_HELDOUT_RANGE,
                           clip=clip)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def file_provenance(recs: Sequence[Any]) -> list[dict[str, Any]]:
    out = []
    for r in recs:
        path = getattr(r, "path", None)
        entry: dict[str, Any] = {"name": r.name}
        if path is not None and Path(path).is_file():
            entry["path"] = str(path)
            entry["sha256"] = sha256_file(Path(path))
        out.append(entry)
    return out


# --------------------------------------------------------------------------- run


def run(args: argparse.Namespace) -> int:
    # Lazy: these import scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import estimate_rest_pose
    from facestream.calibration.regions import KinematicRegions, parse_k_rule

    refuse_overwrite((args.out, args.json_path), force=args.force)
    opts = loader_options(args)
    rate_hz = opts.rate_hz
    if rate_hz is None:  # --rate native: the first training file's rate
        rate_hz, first = native_rate_hz(args.train)
        print(f"model rate {rate_hz:g} Hz (native: {first})")
        opts = replace(opts, rate_hz=rate_hz)
    layout = opts.layout
    heads = opts.head_marker_names
    rule = parse_k_rule(args.k_rule)
    if args.k > layout.n_markers:
        raise CommandError(f"--k {args.k} is larger than the {layout.n_markers} layout markers")
    # Validate the ranges before the (slow) loading.
    for opt, text in (("--train", args.train_range), ("--heldout", args.heldout_range)):
        if text is not None and not text.strip():
            raise CommandError(f"{opt} is empty; give sentence numbers such as 1-30")
    if args.stream:
        files = [f for group in sentence_groups(args.train) for f in group]
        st = stream_training(*split_recordings(files, args.train_range, args.heldout_range), opts)
        train: Any = st.train
        heldout: Any = st.heldout
        tr_nums, ho_nums, rest = st.train_numbers, st.heldout_numbers, st.rest_positions_mm
        rest_note = st.rest_note
        train_items, heldout_items = st.train_files, st.heldout_files
        aligned, n_files = st.head_aligned_files, len(train_items) + len(heldout_items)
        loading: list[str] = []
    else:
        recs = load_sentences(args.train, layout, **opts.load_kwargs())
        train, heldout, tr_nums, ho_nums = split_recordings(recs, args.train_range,
                                                            args.heldout_range)
        rest_notes: list[str] = []
        rest = np.asarray(estimate_rest_pose(train, notes=rest_notes, **opts.rest_kwargs()),
                          dtype=np.float64)
        rest_note = " ".join(rest_notes)
        train_items, heldout_items = train, heldout
        aligned, n_files = sum(1 for r in recs if r.report.head_markers), len(recs)
        # What loading did (pose filter, rigid-fit RMS, gap model), as clean reports it.
        loading = summarize_by_folder([r.report for r in recs])
    params: dict[str, Any] = {}
    if args.method == "srrqr":
        params["f"] = args.srrqr_f
    if args.method == "exhaustive":
        params["objective"] = args.exhaustive_objective
    if args.method == "optimal":
        params.update(optimal_params(args))
    cons = constraints_from_args(args, layout, rest)
    if cons is not None:
        params["constraints"] = cons
    # The error-vs-k curve reruns the selector per k: a certified search per k would
    # take a budget each, and k below the included markers cannot meet constraints.
    curve = args.method != "optimal" and cons is None
    if not curve and rule.kind == "tolerance":
        raise CommandError("--k-rule tolerance needs the error-vs-k curve, which --method "
                           "optimal and selection constraints do not compute; give a fixed --k")
    bar = progress_bar(0, "error vs k", quiet=args.quiet)

    def tick(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    est = KinematicRegions(
        k=args.k, method=args.method, k_rule=str(rule), max_k=args.max_k,
        method_params=params, progress=tick, curve=curve,
    )
    try:
        est.fit(train, rest_positions_mm=rest, heldout=heldout or None, marker_ids=layout.ids)
    finally:
        bar.close()
    metrics = est.metrics()
    provenance = {
        "created_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "facestream_version": str(facestream.__version__),
        "train_sentences": list(tr_nums),
        "heldout_sentences": list(ho_nums),
        "train_files": file_provenance(train_items),
        "heldout_files": file_provenance(heldout_items),
        "method_params": {k: v for k, v in params.items() if k != "constraints"}
                         | ({"constraints": cons.as_dict(layout.ids)} if cons is not None else {}),
        "k_rule": str(rule),
        "rest_pose": "estimate_rest_pose(training sentences"
                     + (f", frames {opts.rest_frame_range[0]}:{opts.rest_frame_range[1]})"
                        if opts.rest_frame_range else ", first 250 ms)") + f": {rest_note}",
        "loader": {
            "label_map": args.label_map, "max_gap_ms": opts.max_gap_ms,
            "resample": opts.resample, "head_markers": list(heads),
            "head_alignment": opts.head_alignment,
            "head_aligned_files": aligned, "files": n_files, "streamed": bool(args.stream),
            "pose_cutoff_hz": opts.pose_cutoff_hz, "gap_fill": opts.gap_fill,
            "summary": loading,
        },
        "command": " ".join(["facestream", "calibrate", *sys.argv[2:]]) if sys.argv else "",
    }
    mesh = build_mesh(args.mesh, layout, rest, est.selected_indices_, est.coefficients_)
    model = RegionModelFile(
        layout=layout,
        rest_positions_mm=rest,
        selected_ids=est.selected_ids_,
        coefficients=est.coefficients_,
        head_marker_ids=tuple(layout.ids[layout.index_of_name(n)] for n in heads),
        rate_hz=float(rate_hz),  # every file was loaded (resampled) at this rate
        method=args.method,
        metrics=metrics,
        provenance=provenance,
        mesh=mesh,
    )
    out = Path(args.out)
    save_model(out, model)
    report = {
        "model_id": model.model_id,
        "model_file": str(out),
        "method": args.method,
        "k": est.k_,
        "selected_ids": list(est.selected_ids_),
        "selected_names": [layout.names[i] for i in est.selected_indices_],
        "coefficients": est.coefficients_.tolist(),
        "marker_ids": list(layout.ids),
        **{k: v for k, v in metrics.items() if k not in ("selected_ids", "k", "method")},
        "mesh": None if mesh is None else {"source": mesh.source,
                                           "vertices": int(mesh.vertices_mm.shape[0]),
                                           "registration_residual_mm":
                                               mesh.registration_residual_mm},
        "provenance": provenance,
    }
    if args.json_path:
        atomic_write_bytes(args.json_path,
                           (json.dumps(report, indent=1, allow_nan=False) + "\n").encode())
    print_summary(est, layout, model.model_id, out)
    if args.method == "optimal":
        print_certificate(est.selection_.details, layout)
    if rule.kind == "gap":
        note_gap(est.r_diag_, est.k_)
    if opts.head_alignment == "off":
        print("head alignment: off")
    else:
        print(f"head alignment on {','.join(heads)} ({opts.head_alignment}): "
              f"{aligned} of {n_files} files aligned")
    for line in loading:
        print(f"loading: {line}")
    print(rest_note)
    return 0


def build_mesh(spec: str, layout: Layout, rest: Any, indices: Any, coefficients: Any) -> Any:
    """The dense mesh for the model, or None (``--mesh none`` or mesh unavailable)."""
    if spec.strip().lower() == "none":
        return None
    # Lazy: scipy's spatial and sparse modules cost ~0.2 s of imports, which --help must not pay.
    from facestream.calibration.mesh import mesh_for_model

    try:
        return mesh_for_model(spec, layout, rest, list(indices), coefficients)
    except (ValueError, OSError) as exc:
        raise CommandError(f"--mesh {spec}: {exc}") from None


def print_certificate(d: dict[str, Any], layout: Layout) -> None:
    """The optimal method's certificate (or certified gap) and its n best subsets."""
    what = "residual" if d["objective"] == "residual" else "sigma_k"
    if d["certified"]:
        state = "certified optimal"
    else:
        state = f"not certified: gap {100 * d['gap']:.2f} % ({d.get('reason', '')})"
    print(f"optimal ({what}): best {d['optimum']:.2f} mm, bound {d['bound']:.2f} mm, {state}, "
          f"{d['time_s']:.1f} s")
    if len(d["nbest"]) > 1:
        print(f"the {len(d['nbest'])} best subsets (layout ids, {what} mm):")
        for x in d["nbest"]:
            ids = " ".join(f"{layout.ids[i]:>3}" for i in sorted(x["indices"]))
            print(f"  {ids}   {x['value']:.2f}")


#: Below this |r_kk| / |r_k+1,k+1| the gap rule's answer is reported as weak.
CLEAR_GAP_RATIO = 2.0


def note_gap(r_diag: Sequence[float], k: int) -> None:
    """Print the drop the gap rule found, and say so when it is not a clear gap."""
    d = list(r_diag)
    ratio = d[k - 1] / d[k] if k < len(d) and d[k] > 0 else float("inf")
    print(f"gap rule: |r_kk|/|r_k+1,k+1| = {ratio:.3g} at k={k}")
    if ratio < CLEAR_GAP_RATIO:
        print(f"note: no clear gap in the CPQR diagonal (largest drop {ratio:.3g} < "
              f"{CLEAR_GAP_RATIO:g}); the data has no sharp rank, so prefer "
              "--k-rule tolerance:MM or a fixed --k")


def print_summary(est: Any, layout: Layout, model_id: str, out: Path) -> None:
    names = [f"{layout.ids[i]}:{layout.names[i]}" for i in est.selected_indices_]
    ho = "n/a" if est.heldout_rms_mm_ is None else f"{est.heldout_rms_mm_:.3f} mm"
    print(f"model {model_id} -> {out}")
    print(f"method {est.method}, k={est.k_} ({est.k_rule_}), "
          f"{est.n_frames_train_} training frames ({est.n_frames_dropped_train_} dropped), "
          f"{est.n_frames_heldout_} held-out frames ({est.n_frames_dropped_heldout_} dropped)")
    print("selected (order): " + ", ".join(names))
    print(f"sigma_k {est.sigma_k_:.2f} mm   residual {est.residual_fro_mm_:.1f} mm "
          f"(relative {est.relative_residual_:.4f})")
    print(f"RMS error: train {est.train_rms_mm_:.3f} mm, held-out {ho}")
