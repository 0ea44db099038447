"""``facestream compare``'s bootstrap: each figure's spread over resamples of sentences.

The science is :mod:`facestream.calibration.bootstrap`; this module holds the
command's options, runs it on the sessions ``compare`` loaded (their
per-sentence Grams, no file is read again) and formats its table.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

from facestream.calibration.bootstrap import (
    DEFAULT_RESAMPLES,
    NOT_BOOTSTRAPPED,
    bootstrap_compare,
)
from facestream.calibration.selection import METHODS, SelectionError

#: The figures of the terminal table: JSON key, column title, format.
_COLUMNS = (
    ("overlap", "overlap", "{:.1f}"),
    ("transfer_regret", "regret", "{:.3f}"),
    ("sigma_k_a", "sigma_k a", "{:.1f}"),
    ("sigma_k_b", "sigma_k b", "{:.1f}"),
    ("heldout_rms_a_mm", "held-out a (mm)", "{:.3f}"),
)
#: The contrasts printed (each method minus the reference, paired).
_CONTRASTS = (("overlap", "overlap", "{:+.1f}"), ("transfer_regret", "regret", "{:+.3f}"),
              ("sigma_k_a", "sigma_k a", "{:+.1f}"), ("heldout_rms_a_mm", "held-out a", "{:+.3f}"))


def add_bootstrap_arguments(p: argparse.ArgumentParser) -> None:
    """``--bootstrap N`` and its ``-seed``, ``-methods``, ``-level`` and ``-workers``."""
    p.add_argument("--bootstrap", type=int, default=DEFAULT_RESAMPLES, metavar="N",
                   help=f"resamples of each session's sentences for the spread of overlap, "
                        f"regret, sigma_k and held-out error (default {DEFAULT_RESAMPLES}; "
                        "0: none)")
    p.add_argument("--bootstrap-seed", type=int, default=0, metavar="SEED",
                   help="seed of the resampling (default 0; the same seed gives the same "
                        "resamples)")
    p.add_argument("--bootstrap-methods", default=None, metavar="LIST",
                   help="comma-separated methods to bootstrap (default: every method run "
                        f"except {' and '.join(NOT_BOOTSTRAPPED)}, which spend a search "
                        "budget per run)")
    p.add_argument("--bootstrap-level", type=float, default=0.95, metavar="P",
                   help="coverage of the percentile intervals (default 0.95)")
    p.add_argument("--bootstrap-workers", type=int, default=1, metavar="N",
                   help="processes for the resamples (default 1: this process; 0: one per "
                        "core); worth it only when the bootstrap takes much longer than "
                        "starting the workers (seconds); the figures are the same for any count")


def bootstrap_methods(args: argparse.Namespace, methods: list[str]) -> list[str]:
    """The methods to bootstrap: those asked for, or every method run that can be."""
    if args.bootstrap < 0:
        raise SelectionError(f"--bootstrap {args.bootstrap}: give 0 (none) or a count >= 2")
    if args.bootstrap == 0:
        return []
    if args.bootstrap < 2:
        raise SelectionError("--bootstrap needs at least 2 resamples (or 0 for none)")
    if args.bootstrap_workers < 0:
        raise SelectionError(f"--bootstrap-workers {args.bootstrap_workers}: give 0 (one per "
                             "core) or a count >= 1")
    if not 0.0 < args.bootstrap_level < 1.0:
        raise SelectionError(f"--bootstrap-level {args.bootstrap_level} is not in (0, 1)")
    if args.bootstrap_methods is None:
        return [m for m in methods if m not in NOT_BOOTSTRAPPED]
    wanted = [m.strip() for m in args.bootstrap_methods.split(",") if m.strip()]
    bad = [m for m in wanted if m not in METHODS]
    if bad:
        raise SelectionError(f"--bootstrap-methods: unknown method(s) {', '.join(bad)}")
    budget = [m for m in wanted if m in NOT_BOOTSTRAPPED]
    if budget:
        raise SelectionError(f"--bootstrap-methods: {', '.join(budget)} cannot be bootstrapped "
                             "(a search budget per run)")
    missing = [m for m in wanted if m not in methods]
    if missing:
        raise SelectionError(f"--bootstrap-methods: {', '.join(missing)} not in --methods")
    return wanted


def run_bootstrap(
    args: argparse.Namespace, methods: list[str], k: int, fac: dict[str, dict[str, Any]],
    cons: dict[str, Any], layout: Any, bar: Any,
) -> dict[str, Any]:
    """The bootstrap over both sessions' training sentences (compare's loaded factors), as JSON.

    ``fac[ses]["grams"]`` are the sentences' Grams, ``cons[ses]`` the session's constraints
    (or None); ``bar`` advances by one per resample.
    """
    params = {ses: {m: ({"f": args.srrqr_f} if m == "srrqr" else {})
                    | ({} if cons[ses] is None else {"constraints": cons[ses]})
                    for m in methods} for ses in ("a", "b")}
    bar.set_postfix_str("bootstrap")
    shown = [0]

    def step(done: int, total: int) -> None:  # resamples done so far, reported per chunk
        bar.update(done - shown[0])
        shown[0] = done

    boot = bootstrap_compare(
        fac["a"]["grams"], fac["b"]["grams"], methods, k,
        positions_mm=layout.rest_positions_mm, n_resamples=args.bootstrap,
        seed=args.bootstrap_seed, level=args.bootstrap_level, params=params["a"],
        params_b=params["b"], progress=step, workers=bootstrap_workers(args),
        heldout_a=fac["a"]["heldout_grams"], heldout_b=fac["b"]["heldout_grams"],
    )
    ref = "cpqr" if "cpqr" in methods else methods[0]
    return boot.as_dict(reference=ref) | {
        "definition": (
            "each session's training sentences resampled with replacement (independently for a "
            "and b, the same resamples for every method); per figure the mean, sd and "
            "percentile interval over the resamples; contrasts are paired differences "
            f"method - {ref}, within_noise when the interval holds 0; regret over the best "
            "residual on b among the methods bootstrapped; rest pose and dropped frames fixed "
            "at the full data's")}


def format_bootstrap(boot: dict[str, Any], report: dict[str, Any]) -> str:
    """The bootstrap table: per method mean ± sd [interval], then the paired contrasts."""
    level = 100 * boot["level"]
    lines = [f"bootstrap over sentences: {boot['n_resamples']} resamples of each session's "
             f"training sentences (seed {boot['seed']}); mean ± sd [{level:g} % interval]; "
             "regret over the best residual on b among the methods bootstrapped"]
    width = 30
    first = next(iter(boot["methods"].values()))
    cols = [c for c in _COLUMNS if c[0] in first]  # held-out: only with held-out sentences
    head = f"{'method':<11}" + "".join(f"{t:<{width}}" for _, t, _ in cols)
    lines += [head, "-" * len(head)]
    for m, figs in boot["methods"].items():
        cells = []
        for key, _, fmt in cols:
            s = figs[key]
            cells.append(f"{fmt.format(s['mean'] + 0.0)} ± {fmt.format(s['sd'])} "
                         f"[{fmt.format(s['low'] + 0.0)}, {fmt.format(s['high'] + 0.0)}]")
        lines.append(f"{m:<11}" + "".join(f"{c:<{width}}" for c in cells))
    ref = boot.get("reference")
    if ref and boot["contrasts"]:
        lines.append("")
        lines.append(f"differences to {ref} (method − {ref}): on the full data, then the "
                     "bootstrap's mean and interval on the same resamples; within the noise "
                     "when the interval holds 0")
        for m, con in boot["contrasts"].items():
            parts = []
            for key, title, fmt in _CONTRASTS:
                if key not in con:  # held-out figures: only with held-out sentences
                    continue
                c = con[key]
                full = _full_difference(report, m, ref, key)
                full_txt = "" if full is None else f"{fmt.format(full + 0.0)} "
                if c["low"] == c["high"] == 0.0:
                    verdict = "identical on every resample"
                else:
                    verdict = "within the noise" if c["within_noise"] else "OUTSIDE the noise"
                # + 0.0 turns a -0.0 into 0.0 for printing.
                parts.append(f"{title} {full_txt}(bootstrap {fmt.format(c['mean'] + 0.0)} "
                             f"[{fmt.format(c['low'] + 0.0)}, {fmt.format(c['high'] + 0.0)}]) "
                             f"{verdict}")
            lines.append(f"  {m:<9}" + "; ".join(parts))
    return "\n".join(lines)


def _full_difference(report: dict[str, Any], m: str, ref: str, key: str) -> float | None:
    """The same difference on the full data (compare's point figures)."""
    em, er = report["methods"].get(m, {}), report["methods"].get(ref, {})
    if "stability" not in em or "stability" not in er:
        return None
    if key in ("overlap", "transfer_regret"):
        return float(em["stability"][key] - er["stability"][key])
    if key.startswith("heldout_rms_"):
        ses = key.split("_")[2]
        hm, hr = em[ses]["heldout_rms_mm"], er[ses]["heldout_rms_mm"]
        return None if hm is None or hr is None else float(hm - hr)
    ses = key.rsplit("_", 1)[1]
    return float(em[ses]["sigma_k"] - er[ses]["sigma_k"])


def bootstrap_workers(args: argparse.Namespace) -> int:
    """``--bootstrap-workers``, 0 resolved to the number of cores."""
    return int(args.bootstrap_workers) or (os.cpu_count() or 1)
