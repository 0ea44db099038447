"""The README's findings table, measured on generator-2.0 sessions, with its noise.

    .venv/bin/python benchmarks/findings_table.py                    # data/synth (setup.sh)
    .venv/bin/python benchmarks/findings_table.py --seeds 0,1,2,3,4  # and 5 fresh talkers

1. ``facestream compare`` of CPQR and FSSR at k = 10 on sessions a and b
   (sentences 1-30, held-out 31-50; default data/synth, generator 2.0, seed 0)
   with ``--bootstrap 200``: the markdown table the README quotes (the
   paper's figures beside ours), each figure with its bootstrap sd or 95 %
   interval over resamples of sentences, then one line per claim saying
   whether it holds: a difference holds when the bootstrap interval of the
   paired difference excludes 0, and is within the noise otherwise.
2. ``--seeds``: the same on fresh generator-2.0 sessions of other talkers
   (``facestream synth --seed S``, written under ``--work``): per seed the
   overlaps, regrets and verdicts, and the counts over seeds.
3. The cost of one bootstrap resample: the weighted sum of the sentences'
   Grams and a Cholesky factor (what compare does) beside restacking the
   resampled sentences into A and its QR factor (the straightforward way),
   in the same run, on session a's training sentences.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
METHODS = ("cpqr", "fssr")


def run_compare(a: Path, b: Path, out: Path, resamples: int, seed: int) -> dict[str, Any]:
    """``facestream compare`` in this process; its JSON."""
    from facestream.service.cli import main

    js = out / "compare.json"
    argv = ["compare", str(a), str(b), "--k", "10", "--methods", ",".join(METHODS),
            "--bootstrap", str(resamples), "--bootstrap-seed", str(seed), "--quiet",
            "--json", str(js)]
    with contextlib.redirect_stdout(io.StringIO()):  # compare's own table: not ours to print
        rc = main(argv)
    if rc != 0:
        raise SystemExit(f"facestream compare {a} {b} exited {rc}")
    rep: dict[str, Any] = json.loads(js.read_text())
    return rep


def _pm(s: dict[str, Any], fmt: str) -> str:
    return f"{fmt.format(s['mean'])} ± {fmt.format(s['sd'])}"


def _iv(s: dict[str, Any], fmt: str) -> str:
    return f"[{fmt.format(s['low'])}, {fmt.format(s['high'])}]"


def findings_table(rep: dict[str, Any]) -> str:
    """The README's markdown table: ours (with the bootstrap's spread) beside the paper's."""
    boot = rep["bootstrap"]
    paper = rep.get("paper") or {}
    lines = [
        "| | selection (layout ids, in order) a / b | σ₁₀ a / b (mm) | residual ‖A − A_S C‖_F "
        "a / b (mm) | overlap a/b | transfer regret | held-out RMS a / b (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in METHODS:
        e, bm = rep["methods"][m], boot["methods"][m]
        ids = " / ".join(" ".join(str(i) for i in e[s]["selected_ids"]) for s in ("a", "b"))
        sig = " / ".join(f"{e[s]['sigma_k']:.1f} ± {bm[f'sigma_k_{s}']['sd']:.1f}"
                         for s in ("a", "b"))
        res = " / ".join(f"{e[s]['residual_fro_mm']:.1f} ± {bm[f'residual_{s}_mm']['sd']:.1f}"
                         for s in ("a", "b"))
        st = e["stability"]
        ov = f"{st['overlap']} of 10 {_iv(bm['overlap'], '{:.0f}')}"
        rg = f"{st['transfer_regret']:.3f} {_iv(bm['transfer_regret'], '{:.3f}')}"
        ho = " / ".join("n/a" if e[s]["heldout_rms_mm"] is None
                        else f"{e[s]['heldout_rms_mm']:.3f} ± {bm[f'heldout_rms_{s}_mm']['sd']:.3f}"
                        for s in ("a", "b"))
        lines.append(f"| facestream {m.upper()} | {ids} | {sig} | {res} | {ov} | {rg} | {ho} |")
        if m in paper:
            p = paper[m]
            pids = " / ".join(" ".join(str(i) for i in p[s]["selected_ids"]) for s in ("a", "b"))
            lines.append(f"| paper {m.upper()} | {pids} | {p['a']['sigma_k']} / "
                         f"{p['b']['sigma_k']} | {p['a']['residual_fro_mm']} / "
                         f"{p['b']['residual_fro_mm']} | {p['overlap']} of 10 | | |")
    return "\n".join(lines)


def _contrast(rep: dict[str, Any], figure: str) -> tuple[float, dict[str, Any]]:
    """FSSR − CPQR on the full data and its bootstrap contrast."""
    e = rep["methods"]
    if figure in ("overlap", "transfer_regret"):
        full = e["fssr"]["stability"][figure] - e["cpqr"]["stability"][figure]
    elif figure.startswith("heldout_rms_"):
        full = _value(rep, "fssr", figure) - _value(rep, "cpqr", figure)
    else:
        key, ses = {"sigma_k_a": ("sigma_k", "a"), "sigma_k_b": ("sigma_k", "b"),
                    "residual_a_mm": ("residual_fro_mm", "a"),
                    "residual_b_mm": ("residual_fro_mm", "b")}[figure]
        full = e["fssr"][ses][key] - e["cpqr"][ses][key]
    return float(full), rep["bootstrap"]["contrasts"]["fssr"][figure]


#: Per claim: figure, format, what it measures, then what a difference FSSR − CPQR < 0 and
#: > 0 means when its interval excludes 0.
CLAIMS = (
    ("overlap", "{:+.0f}", "stability (overlap a/b, of 10)",
     "CPQR keeps more markers: the paper's claim holds",
     "FSSR keeps more markers: the paper's claim is reversed"),
    ("transfer_regret", "{:+.3f}", "transfer regret (a's selection on b over the best on b; "
     "lower is better)", "FSSR's selection transfers better", "CPQR's selection transfers better"),
    ("residual_a_mm", "{:+.1f}", "residual on a (mm)", "FSSR's is smaller, as in the paper",
     "CPQR's is smaller"),
    ("residual_b_mm", "{:+.1f}", "residual on b (mm)", "FSSR's is smaller, as in the paper",
     "CPQR's is smaller"),
    ("sigma_k_a", "{:+.1f}", "σ₁₀ on a (mm)", "CPQR's is larger", "FSSR's is larger"),
    ("sigma_k_b", "{:+.1f}", "σ₁₀ on b (mm)", "CPQR's is larger", "FSSR's is larger"),
    ("heldout_rms_a_mm", "{:+.3f}", "held-out RMS error on a (mm; sentences 31-50)",
     "FSSR's is smaller", "CPQR's is smaller"),
    ("heldout_rms_b_mm", "{:+.3f}", "held-out RMS error on b (mm)", "FSSR's is smaller",
     "CPQR's is smaller"),
)


def _value(rep: dict[str, Any], m: str, figure: str) -> float:
    e = rep["methods"][m]
    if figure in ("overlap", "transfer_regret"):
        return float(e["stability"][figure])
    if figure.startswith("heldout_rms_"):
        return float(e[figure.split("_")[2]]["heldout_rms_mm"])
    key, ses = {"sigma_k_a": ("sigma_k", "a"), "sigma_k_b": ("sigma_k", "b"),
                "residual_a_mm": ("residual_fro_mm", "a"),
                "residual_b_mm": ("residual_fro_mm", "b")}[figure]
    return float(e[ses][key])


def verdicts(rep: dict[str, Any]) -> list[str]:
    """One line per claim: both figures, the difference, its bootstrap interval, what holds."""
    out = []
    for figure, fmt, title, neg, pos in CLAIMS:
        if figure not in rep["bootstrap"]["contrasts"]["fssr"]:
            continue  # held-out figures: only with held-out sentences
        full, c = _contrast(rep, figure)
        if c["within_noise"]:
            state = "within the noise (the interval holds 0): neither is shown better"
        else:
            state = (neg if c["mean"] < 0 else pos) + " (the interval excludes 0)"
        plain = fmt.replace("+", "")
        out.append(
            f"- {title}: CPQR {plain.format(_value(rep, 'cpqr', figure))}, FSSR "
            f"{plain.format(_value(rep, 'fssr', figure))}; FSSR − CPQR {fmt.format(full)}, "
            f"bootstrap {fmt.format(c['mean'])} [{fmt.format(c['low'])}, "
            f"{fmt.format(c['high'])}]: {state}.")
    return out


def seed_rows(seeds: list[int], work: Path, resamples: int) -> list[dict[str, Any]]:
    from facestream.calibration.synth import write_sessions

    rows = []
    for s in seeds:
        folder = work / f"seed{s}"
        if not (folder / "b" / "manifest.json").is_file():
            write_sessions(folder, seed=s, recorded=True)
        t0 = time.perf_counter()
        rep = run_compare(folder / "a", folder / "b", folder, resamples, seed=s)
        rows.append({"seed": s, "rep": rep, "time_s": time.perf_counter() - t0})
        print(f"  seed {s}: compare with {resamples} resamples in "
              f"{rows[-1]['time_s']:.0f} s", file=sys.stderr)
    return rows


def seeds_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| seed | overlap CPQR | overlap FSSR | FSSR − CPQR overlap [95 %] | regret CPQR | "
             "regret FSSR | FSSR − CPQR regret [95 %] |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        rep = r["rep"]
        st = {m: rep["methods"][m]["stability"] for m in METHODS}
        _, co = _contrast(rep, "overlap")
        _, cr = _contrast(rep, "transfer_regret")
        lines.append(
            f"| {r['seed']} | {st['cpqr']['overlap']} | {st['fssr']['overlap']} | "
            f"{co['mean']:+.1f} [{co['low']:+.0f}, {co['high']:+.0f}]"
            f"{' within noise' if co['within_noise'] else ''} | "
            f"{st['cpqr']['transfer_regret']:.3f} | {st['fssr']['transfer_regret']:.3f} | "
            f"{cr['mean']:+.3f} [{cr['low']:+.3f}, {cr['high']:+.3f}]"
            f"{' within noise' if cr['within_noise'] else ''} |")
    ov = {m: [r["rep"]["methods"][m]["stability"]["overlap"] for r in rows] for m in METHODS}
    rg = {m: [r["rep"]["methods"][m]["stability"]["transfer_regret"] for r in rows]
          for m in METHODS}
    worse = sum(c > f for c, f in zip(rg["cpqr"], rg["fssr"], strict=True))
    ov_noise = sum(_contrast(r["rep"], "overlap")[1]["within_noise"] for r in rows)
    rg_noise = sum(_contrast(r["rep"], "transfer_regret")[1]["within_noise"] for r in rows)
    n = len(rows)
    diffs = [c - f for c, f in zip(ov["cpqr"], ov["fssr"], strict=True)]
    sd = statistics.stdev(diffs) if n > 1 else 0.0
    lines.append("")
    lines.append(
        f"Over {n} seeds: CPQR kept {min(ov['cpqr'])}-{max(ov['cpqr'])} of its 10 markers "
        f"(mean {statistics.mean(ov['cpqr']):.1f}), FSSR {min(ov['fssr'])}-{max(ov['fssr'])} "
        f"(mean {statistics.mean(ov['fssr']):.1f}); the overlap difference was within the "
        f"noise in {ov_noise} of {n}; per seed CPQR − FSSR "
        f"{', '.join(f'{d:+d}' for d in diffs)} (mean {statistics.mean(diffs):+.1f}, sd "
        f"{sd:.1f}). CPQR's transfer regret was worse than FSSR's in {worse} of "
        f"{n} (mean {statistics.mean(rg['cpqr']):.3f} against {statistics.mean(rg['fssr']):.3f}); "
        f"that difference was within the noise in {rg_noise} of {n}.")
    return "\n".join(lines)


def resample_cost(a: Path, b: Path, repeats: int = 20) -> str:
    """ms per resample: Gram weighted sum + Cholesky beside restacking A + QR, same counts."""
    from facestream.calibration.bootstrap import resample_counts, sentence_grams
    from facestream.calibration.gram import factor_streamed_gram
    from facestream.calibration.matrix import build_displacement_matrix
    from facestream.calibration.recordings import estimate_rest_pose
    from facestream.calibration.selection_factor import triangular_factor
    from facestream.service.cli import build_parser
    from facestream.service.commands._loader_options import loader_options
    from facestream.service.commands.calibrate import load_sentences, split_recordings

    # compare's own parser and loader options, so the sentences are loaded as compare loads them.
    args = build_parser(["compare"]).parse_args(["compare", str(a), str(b)])
    opts = loader_options(args)
    recs = load_sentences([str(a)], opts.layout, **opts.load_kwargs())
    train, _, _, _ = split_recordings(recs, None, None)
    rest = np.asarray(estimate_rest_pose(train, **opts.rest_kwargs()), dtype=np.float64)
    sentence_grams(train[:1], rest)  # warm: the first call imports the Gram pass
    t0 = time.perf_counter()
    sg = sentence_grams(train, rest)
    once_ms = 1e3 * (time.perf_counter() - t0)
    counts = resample_counts(sg.n_sentences, repeats, np.random.default_rng(0))
    gram_s, stack_s, worst = [], [], 0.0
    for c in counts:
        t0 = time.perf_counter()
        r1 = factor_streamed_gram(sg.resampled(c))
        gram_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        picked = [rec for rec, n in zip(train, c, strict=True) for _ in range(int(n))]
        r2 = triangular_factor(build_displacement_matrix(picked, rest).matrix_mm)
        stack_s.append(time.perf_counter() - t0)
        g1, g2 = r1.T @ r1, r2.T @ r2
        worst = max(worst, float(np.abs(g1 - g2).max() / np.abs(g2).max()))
    g_ms, s_ms = 1e3 * statistics.median(gram_s), 1e3 * statistics.median(stack_s)
    return (f"one bootstrap resample of {a.name}'s {sg.n_sentences} training sentences "
            f"({int(sg.n_frames.sum())} frames, {sg.n_markers} markers), median of {repeats}: "
            f"the sentences' Grams summed + Cholesky {g_ms:.2f} ms, A restacked + QR "
            f"(baseline) {s_ms:.2f} ms, ratio {s_ms / g_ms:.1f}x; the Grams once "
            f"{once_ms:.0f} ms; the two factors' RᵀR agree to {worst:.1e} relative")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sessions", nargs="*", default=[str(ROOT / "data/synth/a"),
                                                   str(ROOT / "data/synth/b")],
                   help="sessions a and b (default data/synth/a data/synth/b)")
    p.add_argument("--resamples", type=int, default=200, help="bootstrap resamples (default 200)")
    p.add_argument("--seeds", default="",
                   help="comma-separated talker seeds to add, e.g. 0,1,2,3,4")
    p.add_argument("--work", default=None, help="folder for the seeds' sessions (default: a "
                                                "temporary folder)")
    args = p.parse_args(argv)
    if len(args.sessions) != 2:
        p.error("give two sessions (a and b) or none")
    a, b = (Path(s) for s in args.sessions)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rep = run_compare(a, b, Path(tmp), args.resamples, seed=0)
        took = time.perf_counter() - t0
        gen = _generator(a)
        print(f"## {a} and {b} ({gen}), k = 10, sentences "
              f"{_span(rep['sessions']['a']['train_sentences'])}, held-out "
              f"{_span(rep['sessions']['a']['heldout_sentences'])}; ± is the bootstrap sd and "
              f"[ ] the 95 % interval over {args.resamples} resamples of sentences "
              f"(compare took {took:.0f} s)")
        print()
        print(findings_table(rep))
        print()
        print("\n".join(verdicts(rep)))
        if args.seeds:
            seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
            work = Path(args.work) if args.work else Path(tmp)
            work.mkdir(parents=True, exist_ok=True)
            print()
            print(f"## fresh generator-2.0 talkers, seeds {args.seeds}")
            print()
            print(seeds_table(seed_rows(seeds, work, args.resamples)))
        print()
        print(resample_cost(a, b))
    return 0


def _generator(folder: Path) -> str:
    try:
        man = json.loads((folder / "manifest.json").read_text())
        return f"generator {man['generator_version']}, seed {man['seed']}"
    except (OSError, ValueError, KeyError):
        return "not generated here"


def _span(nums: list[int]) -> str:
    return f"{nums[0]}-{nums[-1]}" if nums else "none"


if __name__ == "__main__":
    sys.exit(main())
