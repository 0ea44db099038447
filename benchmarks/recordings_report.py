"""Report: the loading stage on generator-2.0 sessions, measured against the true head coordinates.

For each seed, the synthetic talker's sessions ``a`` and ``b`` are recorded
as a lab records them (``write_sessions(..., recorded=True)``: re-attached
markers, scale, speaking rate, 0.1-0.3 mm noise, 2-4 degrees / 2-5 mm head
motion in a lab frame, 5-40 frame gaps) and loaded the way the commands load
them (the default loader options: head markers FH_R, FH_C, FH_L, NBR in
``auto`` mode, head pose smoothed at 2 Hz, low-rank gap filling up to
400 ms). Beside it, in the same run, the baseline: per-frame alignment
(``pose_cutoff_hz=0``) and spline gap filling with the former 100 ms limit.

Figures (issue 10, "What it must show"):

* **align** - head-alignment error against the true head coordinates, RMS
  per marker (3-D distance, over frames, then the mean over markers; the
  worst marker in brackets), after removing one constant rigid transform
  per session (the placement of the head frame). Samples that were
  recorded only. Target < 0.15 mm.
* **fill** - error of the filled samples of the 5-40 frame gaps (all in
  speech) against their true noise-free positions, RMS. Target < 0.6 mm.
* **dropped** - frames still holding a NaN, share of all frames. Target < 2 %.
* **CPQR** - whether CPQR (k = 10, sentences 1-30, rest pose by
  ``estimate_rest_pose``, the same estimator on the cleaned data and on the
  truth) on the cleaned data (moved by that one transform into the truth's
  frame) selects the same markers as on the true head coordinates.
  Target: 4 of 5 seeds (both sessions). Beside it, the selection's own
  sensitivity: the same cleaned data with the truth's rest pose (the rest
  pose alone, off by a few hundredths of a mm, can change a pivot), and how
  often CPQR on the truth plus fresh white noise of 0.1 mm (the size of the
  alignment error) still equals the truth's. The variant "plain rest" is
  the default loading with the plain-median rest pose (``register=False``).
* **against the true face** - the same comparison cancels the rest
  estimator's own error (both sides share the marker noise), so beside it:
  each rest pose's RMS distance from the talker's noise-free rest (the
  manifest's ``rest_positions_mm``), and whether CPQR on the cleaned data
  equals CPQR on the truth about that true rest (a stricter reference: an
  oracle rest no calibration has).
* **margin** - how near-tied the truth's own CPQR is: at each of its K
  pivot steps, the relative gap ``(|R_ii| - n2) / |R_ii|`` between the
  chosen column's projected norm and the runner-up's ``n2`` (the largest
  ``||R[i:, j]||``, j > i, of the pivoted factor); the smallest over the
  steps, with the two markers. Where the cleaned selection differs, the
  step at which the truth's pivot lost to its runner-up and that step's gap
  (every difference on seeds 0-4 is such a swap, at gaps of 0.2-1.1 %: a
  rest pose a hundredth of a mm off is enough to flip it).

Run: ``.venv/bin/python benchmarks/recordings_report.py [--seeds 0 1 2 3 4]
[--sentences 50]``. Prints a table; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import scipy.linalg as sla
from facestream.calibration.c3d_io import read_c3d
from facestream.calibration.kabsch import solve_rigid
from facestream.calibration.layout import default_layout
from facestream.calibration.matrix import build_displacement_matrix
from facestream.calibration.recordings import estimate_rest_pose, load_session
from facestream.calibration.selection import select_columns
from facestream.calibration.synth import TRUTH_FILE, read_truth, write_sessions

HEADS = ["FH_R", "FH_C", "FH_L", "NBR"]
K = 10
TRAIN = 30
RENOISE_MM = 0.1
RENOISE_DRAWS = 5


def _truth(folder: Path) -> tuple[list[np.ndarray], list[Any], list[dict[str, Any]]]:
    truths = read_truth(folder / TRUTH_FILE)
    man = json.loads((folder / "manifest.json").read_text())
    heads, tr_list = [], []
    for s in man["sentences"]:
        name = Path(s["file"]).stem
        raw = read_c3d(folder / s["file"])
        heads.append(truths[name].head_positions_mm(raw.positions))
        tr_list.append(truths[name])
    return heads, tr_list, man["sentences"]


def _constant_transform(cleaned: list[np.ndarray], truth: list[np.ndarray], mask: list[np.ndarray]):  # type: ignore[no-untyped-def]
    """One rigid transform cleaned -> truth over all recorded samples of the session."""
    src = np.concatenate([c[m] for c, m in zip(cleaned, mask, strict=True)])
    dst = np.concatenate([t[m] for t, m in zip(truth, mask, strict=True)])
    ok = np.isfinite(src).all(axis=1)
    fit = solve_rigid(src[ok][None], dst[ok][None])
    return fit.rotation[0], fit.translation_mm[0]


def _rest(positions: list[np.ndarray], like: list[Any], register: bool) -> np.ndarray:
    """The rest pose as calibrate takes it (``estimate_rest_pose``: the opening 250 ms).

    ``like`` are the loaded recordings the positions stand in for (their
    rate and head-alignment report), so the truth and the cleaned data get
    the same estimator.
    """
    recs = [replace(r, positions_mm=p) for r, p in zip(like, positions, strict=True)]
    return np.asarray(estimate_rest_pose(recs, register=register), dtype=np.float64)


def _cpqr(positions: list[np.ndarray], rest: np.ndarray) -> tuple[int, ...]:
    recs = [SimpleNamespace(name=f"s{i}", positions_mm=p) for i, p in enumerate(positions)]
    dm = build_displacement_matrix(recs, rest)
    return tuple(sorted(select_columns(dm.matrix_mm, K, "cpqr").indices))


def _pivot_steps(
    positions: list[np.ndarray], rest: np.ndarray, names: list[str]
) -> list[tuple[float, str, str]]:
    """Per CPQR step (the first K): the relative gap to the runner-up, the pivot, the runner-up.

    From dgeqp3's pivoted factor of A: after i steps, column j's projected
    norm is ``||R[i:, j]||`` (the norms the pivoting compares), so the gap
    at step i is ``(|R_ii| - max_{j > i} ||R[i:, j]||) / |R_ii|``.
    """
    recs = [SimpleNamespace(name=f"s{i}", positions_mm=p) for i, p in enumerate(positions)]
    a = build_displacement_matrix(recs, rest).matrix_mm
    r, piv = sla.qr(a, mode="r", pivoting=True, check_finite=False)
    out = []
    for i in range(K):
        later = np.linalg.norm(r[i:, i + 1 :], axis=0)
        j = int(np.argmax(later))
        gap = float((abs(r[i, i]) - later[j]) / abs(r[i, i]))
        out.append((gap, names[int(piv[i])], names[int(piv[i + 1 + j])]))
    return out


def _measure(folder: Path, lay: Any, register: bool = True, **load_kw: Any) -> dict[str, Any]:
    truth, truths, sentences = _truth(folder)
    t0 = time.perf_counter()
    load_kw = {"head_marker_names": HEADS} | load_kw
    recs = load_session(folder, lay, head_alignment="auto", **load_kw)
    load_s = time.perf_counter() - t0
    cleaned = [r.positions_mm for r in recs]
    recorded = [~tr.gap_mask(lay.n_markers) for tr in truths]
    keep = [m & np.isfinite(c).all(axis=2) for m, c in zip(recorded, cleaned, strict=True)]
    rot, trans = _constant_transform(cleaned, truth, keep)
    moved = [c @ rot.T + trans for c in cleaned]
    sq = np.zeros(lay.n_markers)
    cnt = np.zeros(lay.n_markers)
    for mv, tr, k in zip(moved, truth, keep, strict=True):
        e2 = np.sum((mv - tr) ** 2, axis=2)
        sq += np.where(k, e2, 0.0).sum(axis=0)
        cnt += k.sum(axis=0)
    per_marker = np.sqrt(sq / np.maximum(cnt, 1))
    fill_sq, fill_n = 0.0, 0
    for mv, tr, s in zip(moved, truths, sentences, strict=True):
        lut = {
            (int(f), int(m)): i
            for i, (f, m) in enumerate(zip(tr.gap_frames, tr.gap_markers, strict=True))
        }
        for g in s["gaps"]:
            if not 5 <= g["n_frames"] <= 40:
                continue
            m = lay.index_of_name(g["marker"])
            for f in range(g["start_frame"], g["start_frame"] + g["n_frames"]):
                v = mv[f, m]
                if np.isfinite(v).all():
                    fill_sq += float(np.sum((v - tr.gap_clean_mm[lut[(f, m)]]) ** 2))
                    fill_n += 1
    frames = sum(c.shape[0] for c in cleaned)
    dropped = sum(r.dropped_frames for r in recs)
    # Both in the truth's head frame: the rest pose is a per-coordinate
    # median, which a rotation of the frame changes a little.
    train = recs[:TRAIN]
    rest_clean = _rest(moved[:TRAIN], train, register)
    rest_true = _rest(truth[:TRAIN], train, register)
    sel_clean = _cpqr(moved[:TRAIN], rest_clean)
    sel_true = _cpqr(truth[:TRAIN], rest_true)
    # The same cleaned data with the truth's rest pose: how much of a
    # difference is the rest pose alone (the opening frames' alignment error).
    sel_true_rest = _cpqr(moved[:TRAIN], rest_true)
    rest_diff = rest_clean - rest_true
    # Against the talker's true face (the manifest's noise-free rest, in the
    # truth's frame): the estimator's own error, which the comparison above
    # cancels, and the selection on the truth about that true rest.
    face = np.asarray(json.loads((folder / "manifest.json").read_text())["rest_positions_mm"])
    sel_oracle = _cpqr(truth[:TRAIN], face)
    # The selection's own sensitivity: the truth with fresh white noise of
    # RENOISE_MM added (the alignment's error is of that size).
    steps = _pivot_steps(truth[:TRAIN], rest_true, list(lay.names))
    i_min = int(np.argmin([g for g, _, _ in steps]))
    margin = (steps[i_min][0], i_min, steps[i_min][1], steps[i_min][2])
    # Where the cleaned selection differs: the truth's gap at the step whose
    # pivot it lost to the marker it took instead.
    lost = {lay.names[i] for i in set(sel_true) - set(sel_clean)}
    took = {lay.names[i] for i in set(sel_clean) - set(sel_true)}
    swaps = [
        f"step {i + 1} {p} over {q} by {100 * g:.2f} %"
        for i, (g, p, q) in enumerate(steps)
        if p in lost and q in took
    ]
    rng = np.random.default_rng(0)
    renoised = [
        _cpqr(noisy, _rest(noisy, train, register)) == sel_true
        for noisy in (
            [t + rng.normal(0.0, RENOISE_MM, t.shape) for t in truth[:TRAIN]]
            for _ in range(RENOISE_DRAWS)
        )
    ]
    return {
        "align_mm": float(per_marker.mean()),
        "align_worst_mm": float(per_marker.max()),
        "worst_marker": lay.names[int(per_marker.argmax())],
        "fill_mm": float(np.sqrt(fill_sq / fill_n)) if fill_n else float("nan"),
        "fill_samples": fill_n,
        "dropped_pct": 100.0 * dropped / frames,
        "same_cpqr": sel_clean == sel_true,
        "same_with_true_rest": sel_true_rest == sel_true,
        "rest_diff_mm": float(np.sqrt(np.mean(np.sum(rest_diff**2, axis=1)))),
        "rest_face_mm": float(np.sqrt(np.mean(np.sum((rest_clean - face) ** 2, axis=1)))),
        "truth_rest_face_mm": float(np.sqrt(np.mean(np.sum((rest_true - face) ** 2, axis=1)))),
        "same_oracle": sel_clean == sel_oracle,
        "n_common": len(set(sel_clean) & set(sel_true)),
        "differ": (
            f"+{','.join(sorted(took))} -{','.join(sorted(lost))} "
            f"({'; '.join(swaps) or 'not a swap of a pivot with its runner-up'})"
        ),
        "margin": margin,
        "renoised_same": int(sum(renoised)),
        "load_s": load_s,
        "warnings": sum(len(r.report.warnings) for r in recs),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--sentences", type=int, default=50)
    ap.add_argument(
        "--six-heads",
        action="store_true",
        help="add a variant aligned on the generator's six head-fixed markers "
        "(FH_R, FH_C, FH_L, TMP_R, TMP_L, NBR)",
    )
    args = ap.parse_args(argv)
    lay = default_layout()
    variants = {
        "this code": {},
        "plain rest": {"register": False},
        "baseline": {
            "pose_cutoff_hz": 0.0,
            "gap_fill": "spline",
            "max_gap_ms": 100.0,
            "register": False,
        },
    }
    if args.six_heads:
        variants["six heads"] = {"head_marker_names": [*HEADS[:3], "TMP_R", "TMP_L", HEADS[3]]}
    rows = []
    with tempfile.TemporaryDirectory(prefix="fs-recordings-") as tmp:
        for seed in args.seeds:
            out = Path(tmp) / f"seed{seed}"
            write_sessions(out, seed=seed, n_sentences=args.sentences, recorded=True)
            for ses in ("a", "b"):
                for name, kw in variants.items():
                    r = _measure(out / ses, lay, **kw)
                    rows.append((seed, ses, name, r))
                    print(
                        f"seed {seed} {ses} {name:9s}: align {r['align_mm']:.3f} mm "
                        f"(worst {r['worst_marker']} {r['align_worst_mm']:.3f}), fill "
                        f"{r['fill_mm']:.3f} mm ({r['fill_samples']} samples), dropped "
                        f"{r['dropped_pct']:.2f} %, CPQR same as truth {r['same_cpqr']} "
                        f"({r['n_common']}/{K}; truth + {RENOISE_MM:g} mm noise: "
                        f"{r['renoised_same']}/{RENOISE_DRAWS} same; with the truth's rest "
                        f"{r['same_with_true_rest']}, rest off by {r['rest_diff_mm']:.3f} mm"
                        f"{'' if r['same_cpqr'] else '; differs ' + r['differ']}; truth's "
                        f"smallest pivot gap {r['margin'][0]:.4f} at step {r['margin'][1] + 1}, "
                        f"{r['margin'][2]} over {r['margin'][3]}), "
                        f"load {r['load_s']:.1f} s, "
                        f"{r['warnings']} warnings",
                        flush=True,
                    )
    print(
        "\n| variant | align RMS/marker mm (worst) | fill RMS mm | dropped % | "
        f"CPQR = truth (sessions) | same, truth's rest pose | rest pose off by, mm | "
        f"truth + {RENOISE_MM:g} mm noise = truth (draws) | rest pose off the true face, mm "
        "(cleaned / truth) | CPQR = CPQR(truth, true face) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in variants:
        sel = [r for _, _, n, r in rows if n == name]
        print(
            f"| {name} | {np.mean([r['align_mm'] for r in sel]):.3f} "
            f"({max(r['align_worst_mm'] for r in sel):.3f}) | "
            f"{np.mean([r['fill_mm'] for r in sel]):.3f} "
            f"(max {max(r['fill_mm'] for r in sel):.3f}) | "
            f"{np.mean([r['dropped_pct'] for r in sel]):.2f} "
            f"(max {max(r['dropped_pct'] for r in sel):.2f}) | "
            f"{sum(r['same_cpqr'] for r in sel)} of {len(sel)} | "
            f"{sum(r['same_with_true_rest'] for r in sel)} of {len(sel)} | "
            f"{np.mean([r['rest_diff_mm'] for r in sel]):.3f} | "
            f"{sum(r['renoised_same'] for r in sel)} of {RENOISE_DRAWS * len(sel)} | "
            f"{np.mean([r['rest_face_mm'] for r in sel]):.4f} / "
            f"{np.mean([r['truth_rest_face_mm'] for r in sel]):.4f} | "
            f"{sum(r['same_oracle'] for r in sel)} of {len(sel)} |"
        )
    print("\nPer seed (this code; both sessions; CPQR = truth needs both):\n")
    print(
        "| seed | align RMS/marker mm | fill RMS mm | dropped % | CPQR = truth | "
        "rest off by mm | truth's smallest pivot gap |"
    )
    print("|---|---|---|---|---|---|---|")
    for s in args.seeds:
        sel = [r for sd, _, n, r in rows if sd == s and n == "this code"]

        def both(fmt: str, key: str, sel: list[dict[str, Any]] = sel) -> str:
            return " / ".join(format(r[key], fmt) for r in sel)

        same = " / ".join("yes" if r["same_cpqr"] else "no" for r in sel)
        gaps = " / ".join(f"{100 * r['margin'][0]:.2f} %" for r in sel)
        print(
            f"| {s} | {both('.3f', 'align_mm')} | {both('.3f', 'fill_mm')} | "
            f"{both('.2f', 'dropped_pct')} | "
            f"{'yes' if all(r['same_cpqr'] for r in sel) else 'no'} ({same}) | "
            f"{both('.3f', 'rest_diff_mm')} | {gaps} |"
        )
    for name in variants:
        for key, what in (
            ("same_cpqr", "CPQR on cleaned data = CPQR on the truth"),
            ("same_with_true_rest", "the same with the truth's rest pose"),
            ("same_oracle", "CPQR on cleaned data = CPQR on the truth about the true face"),
        ):
            ok = sorted(
                s
                for s in args.seeds
                if all(r[key] for sd, _, n, r in rows if sd == s and n == name)
            )
            print(f"{name}: {what} in both sessions: {len(ok)} of {len(args.seeds)} seeds {ok}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
