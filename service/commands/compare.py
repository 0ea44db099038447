"""``facestream compare``: every selector on two sessions, as the paper's Table 1.

For each session the training sentences (default 1-30) give the displacement
matrix and its n x n factor R, once; the held-out sentences (default 31-50;
both defaults clipped to shorter sessions as ``calibrate`` does) give a
second factor. Each selector then runs on the training R at the given k; per
method and session the table shows the first k markers in order, σ_k, the
residual ‖A − A_S C‖_F (mm), the held-out RMS reconstruction error (mm, the
model fitted on the training sentences) and the selection time. Per method the stability
between the sessions follows (see :mod:`facestream.calibration.stability`): overlap and
its hypergeometric p-value, Jaccard, Kuncheva, the mean distance between
optimally matched markers (mm, nominal layout positions) and the transfer
regret: the residual on b of the selection made on a over the *best*
residual on b, the smallest over every method run here (FSSR and the
certified optimum included); the ratio to the same method's own selection on b is
``transfer_regret_same_method``.

The certified best subset (method ``optimal``, see
:mod:`facestream.calibration.selection_optimal`) runs on each session within
``--budget-s`` (default 60 s) for ``--objective`` (default the residual),
and a σ_k search beside it (which says up front when its bound cannot close
at this k, and then certifies only the gap to σ_k(A)). Every method's
``residual_ratio`` (its residual over the certified best residual) and
``sigma_ratio`` (its σ_k over the best σ_k, or over the certified upper
bound when the σ_k search did not close) show how far each heuristic is from
the optimum; ``--nbest N`` lists the N best subsets. Exhaustive search is
run only when Knuth's estimate of its tree (a few random dives, well under a
second) fits its node budget; otherwise it is reported as skipped up front.

Constraints (``--include``, ``--exclude``, ``--quota``, ``--min-spacing-mm``,
``--cost``/``--max-cost``) apply to every method, the certified one included.

Noise. One session pair is one draw: a marker more or less in the overlap may
be chance. ``--bootstrap N`` (default 200) resamples each session's training
sentences with replacement (seeded by ``--bootstrap-seed``) and reruns the
selectors on every resample, from the sentences' own Grams (nothing is
reloaded; see :mod:`facestream.calibration.bootstrap`). The table then gives
each method's overlap, transfer regret, σ_k and held-out error as mean ± sd
with a 95 % interval, and each method's paired difference to CPQR (same resamples),
within the noise when its interval holds 0. Exhaustive and optimal searches
are not bootstrapped (a budget per run); FSSR is the slow one (~0.1 s a run).

The JSON has ``methods.<name>.a|b.selected_ids|sigma_k|residual_fro_mm|
heldout_rms_mm|time_s|residual_ratio|sigma_ratio`` and
``methods.<name>.stability.{overlap,...}``; ``methods.optimal.a|b`` adds
``certified``, ``gap``, ``bound_mm``, ``nbest`` and ``sigma_search``; the paper's published
figures for CPQR and FSSR at k = 10 are under ``paper`` (for the face57 layout only:
the paper's ids are face57 ids; another layout's results carry its own ids).
``bootstrap`` has ``n_resamples``, ``seed``, ``level``, ``methods.<name>.<figure>`` and
``contrasts.<name>.<figure>`` (each ``mean``, ``sd``, ``low``, ``median``, ``high``; contrasts
add ``within_noise``) for the figures overlap, mean_matched_distance_mm, transfer_regret,
transfer_regret_same_method, sigma_k_a/b, residual_a/b_mm and, with held-out sentences,
heldout_rms_a/b_mm; null with ``--bootstrap 0``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.atomic_file import atomic_write_bytes
from facestream.calibration.layout import Layout, default_layout
from facestream.calibration.matrix import (
    DEFAULT_HELDOUT_RANGE,
    DEFAULT_TRAIN_RANGE,
    build_displacement_matrix,
)
from facestream.calibration.plots import plot_region_map, plot_selection_map
from facestream.calibration.recording_report import summarize_session
from facestream.calibration.regions_coefficients import fit_coefficients, rms_errors
from facestream.calibration.selection import (
    METHODS,
    SelectionError,
    estimate_nodes,
    select,
    triangular_factor,
)
from facestream.service.commands._conventions import CommandError, plain_text, progress_bar
from facestream.service.commands._loader_options import (
    LoaderOptions,
    add_loader_arguments,
    loader_options,
)
from facestream.service.commands._selection_options import (
    add_constraint_arguments,
    add_optimal_arguments,
    constraints_from_args,
    optimal_params,
)
from facestream.service.commands.calibrate import load_sentences, split_recordings
from facestream.service.commands.compare_bootstrap import (
    add_bootstrap_arguments,
    bootstrap_methods,
    format_bootstrap,
    run_bootstrap,
)

# Lucero & Munhall, Table 1 and section 4 (S2a / S2b, first 30 sentences, k = 10).
PAPER = {
    "cpqr": {
        "a": {"selected_ids": [40, 34, 13, 38, 47, 42, 6, 56, 11, 36], "sigma_k": 92.2,
              "residual_fro_mm": 578.7},
        "b": {"selected_ids": [40, 34, 13, 38, 48, 47, 11, 36, 42, 49], "sigma_k": 88.5,
              "residual_fro_mm": 531.5},
        "overlap": 8,
    },
    "fssr": {
        "a": {"selected_ids": [39, 52, 35, 47, 7, 11, 43, 56, 38, 13], "sigma_k": 91.7,
              "residual_fro_mm": 532.7},
        "b": {"selected_ids": [35, 41, 50, 11, 20, 43, 56, 37, 7, 13], "sigma_k": 74.3,
              "residual_fro_mm": 496.0},
        "overlap": 4,
    },
}


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "compare",
        help="run every selector on two sessions and compare (the paper's Table 1)",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("session_a", metavar="SESSION_A", help="folder (or file) of session a")
    p.add_argument("session_b", metavar="SESSION_B", help="folder (or file) of session b")
    p.add_argument("--k", type=int, default=10,
                   help="number of markers every selector picks (default 10, as in the paper)")
    p.add_argument("--methods", default=",".join(METHODS),
                   help=f"comma-separated selectors (default all: {','.join(METHODS)})")
    p.add_argument("--train", dest="train_range", default=None,
                   help=f"training sentence numbers in both sessions (default "
                        f"{DEFAULT_TRAIN_RANGE}, clipped to shorter sessions)")
    p.add_argument("--heldout", dest="heldout_range", default=None,
                   help=f"held-out sentence numbers for the held-out RMS error, or 'none' "
                        f"(default {DEFAULT_HELDOUT_RANGE}, clipped to shorter sessions)")
    p.add_argument("--srrqr-f", type=float, default=2.0,
                   help="strong RRQR bound f > 1 on |R11^-1 R12| (default 2)")
    p.add_argument("--exhaustive-objective", choices=("sigma", "residual"), default="sigma",
                   help="what exhaustive search certifies: the largest sigma_k (default) or "
                        "the smallest residual")
    p.add_argument("--exhaustive-max-nodes", type=int, default=200_000,
                   help="node budget of the exhaustive search (default 200000); the search "
                        "is skipped up front when its estimated size exceeds it")
    add_optimal_arguments(p)
    p.add_argument("--json", dest="json_path", default=None, metavar="FILE",
                   help="write the full comparison as JSON (written atomically)")
    p.add_argument("--plots", default=None, help="folder for selection and region PNGs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_bootstrap_arguments(p)
    add_constraint_arguments(p)
    add_loader_arguments(p)
    p.set_defaults(func=run)


def _session_factor(
    path: str, opts: LoaderOptions, train_range: str | None, heldout_range: str | None
) -> dict[str, Any]:
    """Training factor R, rest pose and held-out factor of one session."""
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.bootstrap import sentence_grams
    from facestream.calibration.recordings import estimate_rest_pose

    recs = load_sentences([path], opts.layout, **opts.load_kwargs())
    train, heldout, nums, ho_nums = split_recordings(recs, train_range, heldout_range)
    rest = np.asarray(estimate_rest_pose(train, **opts.rest_kwargs()), dtype=np.float64)
    dm = build_displacement_matrix(train, rest)
    out: dict[str, Any] = {
        "r": triangular_factor(dm.matrix_mm), "rest": rest, "sentences": list(nums),
        "frames": dm.n_frames_used, "dropped": dm.n_frames_dropped,
        "fro_mm": float(np.linalg.norm(dm.matrix_mm)), "heldout_sentences": list(ho_nums),
        "r_heldout": None, "heldout_frames": 0,
        "head_aligned_files": sum(1 for r in recs if r.report.head_markers),
        # What loading did, as calibrate and clean print it.
        "loading": summarize_session([r.report for r in recs]),
        # Each training sentence's own AᵀA: what the bootstrap resamples.
        "grams": sentence_grams(train, rest),
    }
    out["heldout_grams"] = None
    if heldout:
        dh = build_displacement_matrix(heldout, rest)
        out["r_heldout"] = triangular_factor(dh.matrix_mm)
        out["heldout_frames"] = dh.n_frames_used
        out["heldout_grams"] = sentence_grams(heldout, rest)
    return out


def _heldout_rms(fac: dict[str, Any], indices: list[int]) -> float | None:
    """Held-out RMS error (mm) of the model fitted on the training factor."""
    if fac["r_heldout"] is None:
        return None
    c = fit_coefficients(fac["r"], indices)
    return float(rms_errors(fac["r_heldout"], fac["heldout_frames"], indices, c)[0])


def run(args: argparse.Namespace) -> int:
    # Lazy: scipy.stats and scipy.optimize cost ~0.4 s of imports, which --help must not pay.
    from facestream.calibration.stability import compare_selections

    opts = loader_options(args)
    layout = opts.layout
    for opt, text in (("--train", args.train_range), ("--heldout", args.heldout_range)):
        if text is not None and not text.strip():
            raise CommandError(f"{opt} is empty; give sentence numbers such as 1-30")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise SelectionError(
            f"unknown method(s) {', '.join(bad)}; choose from {', '.join(METHODS)}"
        )
    k = int(args.k)
    boot_methods = bootstrap_methods(args, methods)
    n_boot = args.bootstrap if boot_methods else 0
    sessions = {"a": args.session_a, "b": args.session_b}
    bar = progress_bar(2 + 2 * len(methods) + n_boot, "compare", quiet=args.quiet)
    fac: dict[str, dict[str, Any]] = {}
    for name, path in sessions.items():
        bar.set_postfix_str(f"loading {name}")
        fac[name] = _session_factor(path, opts, args.train_range, args.heldout_range)
        bar.update(1)
    cons = {name: constraints_from_args(args, layout, fac[name]["rest"]) for name in sessions}
    results: dict[str, dict[str, Any]] = {}
    for m in methods:
        params: dict[str, Any] = {}
        if m == "srrqr":
            params["f"] = args.srrqr_f
        if m == "exhaustive":
            params = {"objective": args.exhaustive_objective,
                      "max_nodes": args.exhaustive_max_nodes}
        if m == "optimal":
            params = optimal_params(args)
        entry: dict[str, Any] = {}
        for name in sessions:
            bar.set_postfix_str(f"{m} on {name}")
            if m == "exhaustive":
                skip = _exhaustive_skip(fac[name]["r"], k, args)
                if skip:
                    entry = {"skipped": skip}
                    bar.update(2 if name == "a" else 1)
                    break
            run_params = params if cons[name] is None else params | {"constraints": cons[name]}
            try:
                res = select(m, fac[name]["r"], k, **run_params)
            except SelectionError as exc:
                if m != "exhaustive":
                    raise
                entry = {"skipped": str(exc)}
                bar.update(2 if name == "a" else 1)
                break
            entry[name] = _entry(res, layout, fac[name])
            if m == "optimal":
                entry[name] |= _optimal_extra(res, layout, fac[name]["r"], k, run_params)
            bar.update(1)
        results[m] = entry
    ok = {m: e for m, e in results.items() if "skipped" not in e}
    _ratios_to_optimal(ok)
    # The "best residual on b": the smallest over every method run here.
    best_b = min(e["b"]["residual_fro_mm"] for e in ok.values()) if ok else None
    best_method = (min(ok, key=lambda m: ok[m]["b"]["residual_fro_mm"]) if ok else None)
    for e in ok.values():
        st = compare_selections(
            e["a"]["selected_indices"], e["b"]["selected_indices"], r_a=fac["a"]["r"],
            r_b=fac["b"]["r"], positions_mm=layout.rest_positions_mm, best_residual_b=best_b,
        )
        e["stability"] = st.as_dict() | {"best_residual_method": best_method}
    report: dict[str, Any] = {
        "k": k,
        "layout": layout.name,
        "sessions": {n: {"path": p, "train_sentences": fac[n]["sentences"],
                         "heldout_sentences": fac[n]["heldout_sentences"],
                         "frames": fac[n]["frames"], "dropped_frames": fac[n]["dropped"],
                         "heldout_frames": fac[n]["heldout_frames"],
                         "head_aligned_files": fac[n]["head_aligned_files"],
                         "loading": fac[n]["loading"]}
                     for n, p in sessions.items()},
        "transfer_regret_definition": (
            "residual on b of the selection made on a (refitted on b) / the smallest residual "
            f"on b over the methods run ({best_method}); transfer_regret_same_method divides "
            "by the same method's own residual on b"),
        "methods": results,
        # The paper's ids are face57 ids: beside another layout's results they would mislabel.
        "paper": PAPER if k == 10 and is_face57(layout) else None,
        "bootstrap": None,
    }
    if boot_methods:
        report["bootstrap"] = run_bootstrap(args, boot_methods, k, fac, cons, layout, bar)
    bar.close()
    print(format_table(report))
    if report["bootstrap"] is not None:
        print()
        print(format_bootstrap(report["bootstrap"], report))
    for n in sessions:
        for line in fac[n]["loading"]:
            print(f"loading {n}: {line}")
    if args.json_path:
        atomic_write_bytes(args.json_path,
                           (json.dumps(report, indent=1, allow_nan=False) + "\n").encode())
    if args.plots:
        write_plots(Path(args.plots), report, fac, layout)
    return 0


def is_face57(layout: Layout) -> bool:
    """True for the paper's 57-marker layout (ids, names and rest positions)."""
    return layout.same_as(default_layout())


def _entry(res: Any, layout: Any, fac: dict[str, Any]) -> dict[str, Any]:
    """One method's figures on one session."""
    return {
        "selected_indices": list(res.indices),
        "selected_ids": [layout.ids[i] for i in res.indices],
        "selected_names": [layout.names[i] for i in res.indices],
        "sigma_k": res.sigma_k,
        "residual_fro_mm": res.residual_fro,
        "relative_residual": res.residual_fro / fac["fro_mm"],
        "heldout_rms_mm": _heldout_rms(fac, list(res.indices)),
        "time_s": res.time_s,
    }


def _exhaustive_skip(r: Any, k: int, args: argparse.Namespace) -> str:
    """Why exhaustive search is not worth starting (empty: run it)."""
    est = estimate_nodes(r, k, objective=args.exhaustive_objective,
                         limit=args.exhaustive_max_nodes)
    if est <= args.exhaustive_max_nodes:
        return ""
    return (f"not run: an estimated {est:.3g} subsets to visit at k={k} (Knuth's estimate) "
            f"exceed the node budget {args.exhaustive_max_nodes}; see the optimal method")


def _optimal_extra(
    res: Any, layout: Any, r: Any, k: int, params: dict[str, Any]
) -> dict[str, Any]:
    """The certificate of the optimal run, and a search for the other objective beside it."""
    d = res.details
    other = "sigma" if params["objective"] == "residual" else "residual"
    side = select("optimal", r, k, **(params | {"objective": other, "nbest": 1})).details
    searches = {params["objective"]: d, other: side}
    out = {
        "objective": d["objective"], "certified": d["certified"], "gap": d["gap"],
        "bound_mm": d["bound"], "nodes": d["nodes"],
        "nbest": [{"selected_ids": [layout.ids[i] for i in x["indices"]], "value_mm": x["value"]}
                  for x in d["nbest"]],
    }
    for obj, dd in searches.items():
        out[f"{obj}_search"] = {
            "certified": dd["certified"], "gap": dd["gap"], "optimum_mm": dd["optimum"],
            "bound_mm": dd["bound"], "time_s": dd["time_s"],
            "reason": dd.get("reason", ""),
        }
    return out


def _ratios_to_optimal(ok: dict[str, dict[str, Any]]) -> None:
    """Each method's residual and sigma ratios to the certified best, per session."""
    opt = ok.get("optimal")
    if opt is None:
        return
    for ses in ("a", "b"):
        o = opt[ses]
        res_best = o["residual_search"]["optimum_mm"]
        sig = o["sigma_search"]
        # Without a certificate the σ ratio is to the certified upper bound (a lower bound
        # on the true ratio), the residual ratio to the best found (an upper bound on it).
        sig_best = sig["optimum_mm"] if sig["certified"] else sig["bound_mm"]
        for e in ok.values():
            s = e[ses]
            s["residual_ratio"] = s["residual_fro_mm"] / res_best if res_best > 0 else 1.0
            s["sigma_ratio"] = s["sigma_k"] / sig_best if sig_best > 0 else 1.0


def format_table(report: dict[str, Any]) -> str:
    """The terminal table: per method and session, then stability."""
    k = report["k"]
    lines = [f"first {k} markers (ids of layout {report.get('layout', '?')}, in selection order), "
             "sigma_k and residual (mm), "
             "held-out RMS error (mm), selection time (ms), and the residual and sigma_k "
             "ratios to the certified best (res/opt, sig/opt)"]
    head = (f"{'method':<11}{'ses':<4}{'selected ids':<{4 * k + 2}}{'sigma_k':>9}{'residual':>10}"
            f"{'heldout':>9}{'ms':>9}{'res/opt':>9}{'sig/opt':>9}")
    lines.append(head)
    lines.append("-" * len(head))
    paper = report.get("paper") or {}
    for m, e in report["methods"].items():
        if "skipped" in e:
            lines.append(f"{m:<11}skipped: {e['skipped']}")
            continue
        for ses in ("a", "b"):
            s = e[ses]
            ids = " ".join(f"{i:>3}" for i in s["selected_ids"])
            ho = s.get("heldout_rms_mm")
            ho_txt = "n/a" if ho is None else f"{ho:.3f}"
            ratios = "".join("{:>9}".format("" if s.get(x) is None else f"{s[x]:.4f}")
                             for x in ("residual_ratio", "sigma_ratio"))
            lines.append(f"{m:<11}{ses:<4}{ids:<{4 * k + 2}}{s['sigma_k']:>9.1f}"
                         f"{s['residual_fro_mm']:>10.1f}{ho_txt:>9}{1e3 * s['time_s']:>9.2f}"
                         f"{ratios}")
            if m in paper:
                p = paper[m][ses]
                pids = " ".join(f"{i:>3}" for i in p["selected_ids"])
                lines.append(f"{'  paper':<11}{ses:<4}{pids:<{4 * k + 2}}{p['sigma_k']:>9.1f}"
                             f"{p['residual_fro_mm']:>10.1f}")
    opt = report["methods"].get("optimal")
    if opt is not None and "a" in opt:
        lines.append("")
        lines.append("certified best subsets (optimal): ratios above are to the certified best "
                     "residual and sigma_k; without a certificate, to the best found (residual) "
                     "or to the certified bound (sigma_k)")
        for ses in ("a", "b"):
            for obj in ("residual", "sigma"):
                c = opt[ses][f"{obj}_search"]
                state = ("certified" if c["certified"]
                         else f"not certified, gap {100 * c['gap']:.2f} %")
                why = f" ({c['reason']})" if c["reason"] else ""
                lines.append(f"  {ses} {obj:<8} best {c['optimum_mm']:.2f} mm, bound "
                             f"{c['bound_mm']:.2f} mm, {state}, {c['time_s']:.1f} s{why}")
            if len(opt[ses]["nbest"]) > 1:
                lines.append(f"  {ses} the {len(opt[ses]['nbest'])} best subsets "
                             f"({opt[ses]['objective']}):")
                for x in opt[ses]["nbest"]:
                    ids = " ".join(f"{i:>3}" for i in sorted(x["selected_ids"]))
                    lines.append(f"    {ids}   {x['value_mm']:.2f}")
    lines.append("")
    sh = (f"{'method':<11}{'overlap':>8}{'p(hyper)':>11}{'Jaccard':>9}{'Kuncheva':>10}"
          f"{'match mm':>10}{'regret':>8}{'same-meth':>10}")
    best_m = next((e["stability"].get("best_residual_method") for e in report["methods"].values()
                   if "stability" in e), None)
    lines.append("stability between sessions a and b (regret: residual on b with a's selection "
                 f"/ best residual on b, from {best_m}; same-meth: / the method's own on b)")
    lines.append(sh)
    lines.append("-" * len(sh))
    for m, e in report["methods"].items():
        st = e.get("stability")
        if st is None:
            continue
        same = st["transfer_regret_same_method"]
        paper_ov = f"  (paper {paper[m]['overlap']}/{k})" if m in paper else ""
        lines.append(
            f"{m:<11}{st['overlap']:>5}/{k:<2}{st['overlap_p_value']:>11.2e}{st['jaccard']:>9.3f}"
            f"{st['kuncheva']:>10.3f}{st['mean_matched_distance_mm']:>10.1f}"
            f"{st['transfer_regret']:>8.3f}{same:>10.3f}"
            f"{paper_ov}"
        )
    return "\n".join(lines)


def write_plots(
    folder: Path, report: dict[str, Any], fac: dict[str, dict[str, Any]], layout: Any
) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    labels = [str(i) for i in layout.ids]
    for m, e in report["methods"].items():
        if "skipped" in e:
            continue
        plot_selection_map(
            folder / f"selection_{m}.png", layout.rest_positions_mm,
            {"a": e["a"]["selected_indices"], "b": e["b"]["selected_indices"]},
            labels=labels, title=f"{m}: selected markers, sessions a and b (k={report['k']})",
        )
    # Regions of the paper's Figs. 2-3 (lower-lip centre, lip corners, upper-lip centre)
    # for CPQR (face57 ids), where those markers were selected; else the first four selected.
    if "cpqr" in report["methods"] and "skipped" not in report["methods"]["cpqr"]:
        for ses in ("a", "b"):
            s = report["methods"]["cpqr"][ses]["selected_indices"]
            c = fit_coefficients(fac[ses]["r"], s)
            wanted = ([layout.ids.index(i) for i in (40, 34, 38, 36)]
                      if is_face57(layout) else [])
            show = [i for i in wanted if i in s] or list(s[:4])
            for idx in show:
                row = s.index(idx)
                plot_region_map(
                    folder / f"region_cpqr_{ses}_{layout.ids[idx]:02d}_{layout.names[idx]}.png",
                    fac[ses]["rest"], c[row], selected_index=idx, other_selected=s,
                    title=f"session {ses}, CPQR region of marker {layout.ids[idx]} "
                          f"{layout.names[idx]} (order {row + 1})",
                )
    print(f"plots written to {folder}", file=sys.stderr)
