"""Selection options shared by ``calibrate`` and ``compare``: the certified
selector's objective, budget and n-best list, and the constraints every
selector obeys.

Markers are named by layout id or marker name (``--include 13,LID_R``);
regions by the layout's region names (``--quota left_eyelid=1``). The
spacing is measured on the session's estimated rest pose (mm). The result is
one :class:`~facestream.calibration.selection_constraints.SelectionConstraints`,
passed to every selector.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
from facestream.calibration.layout import Layout
from facestream.calibration.selection_constraints import RegionQuota, SelectionConstraints
from facestream.service.commands._conventions import CommandError, float_above, int_in_range

__all__ = [
    "add_constraint_arguments",
    "add_optimal_arguments",
    "constraints_from_args",
    "optimal_params",
]


def add_optimal_arguments(p: argparse.ArgumentParser) -> None:
    """``--objective``, ``--budget-s`` and ``--nbest`` of the optimal method."""
    p.add_argument("--objective", choices=("residual", "sigma"), default="residual",
                   help="what --method optimal certifies: the smallest residual (default) or "
                        "the largest sigma_k")
    p.add_argument("--budget-s", type=float_above(0.0), default=60.0,
                   help="time budget of the certified search, seconds (default 60); when it "
                        "runs out the best subset found is kept with its certified gap")
    p.add_argument("--nbest", type=int_in_range(1, 1000), default=1,
                   help="list the N best subsets, certified (default 1)")


def add_constraint_arguments(p: argparse.ArgumentParser) -> None:
    """The constraint options; every selector obeys them."""
    g = p.add_argument_group("selection constraints (every method obeys them)")
    g.add_argument("--include", default=None, metavar="MARKERS",
                   help="markers that must be selected: layout ids or names, comma-separated")
    g.add_argument("--exclude", default=None, metavar="MARKERS",
                   help="markers that must not be selected: layout ids or names")
    g.add_argument("--quota", action="append", default=[], metavar="REGION=MIN[:MAX]",
                   help="at least MIN (and at most MAX) selected markers in a layout region, "
                        "e.g. left_eyelid=1; repeat for more regions")
    g.add_argument("--min-spacing-mm", type=float, default=0.0, metavar="MM",
                   help="smallest distance between two selected markers at rest, mm")
    g.add_argument("--cost", action="append", default=[], metavar="MARKER=COST",
                   help="cost of a marker (others cost --default-cost); repeat or comma-separate")
    g.add_argument("--default-cost", type=float, default=1.0,
                   help="cost of markers without --cost (default 1)")
    g.add_argument("--max-cost", type=float, default=None,
                   help="largest total cost of the selected markers")


def optimal_params(args: argparse.Namespace) -> dict[str, Any]:
    """The optimal method's parameters from the parsed options."""
    return {"objective": args.objective, "budget_s": float(args.budget_s),
            "nbest": int(args.nbest)}


def _markers(layout: Layout, text: str | None, opt: str) -> tuple[int, ...]:
    if text is None:
        return ()
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        if item.isdigit():
            if int(item) not in layout.ids:
                raise CommandError(f"{opt}: marker id {item} is not in layout {layout.name!r}")
            out.append(layout.ids.index(int(item)))
        elif item in layout.names:
            out.append(layout.names.index(item))
        else:
            raise CommandError(f"{opt}: no marker {item!r} in layout {layout.name!r} "
                               "(give layout ids or names)")
    return tuple(out)


def _quota(layout: Layout, text: str) -> RegionQuota:
    name, sep, counts = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise CommandError(f"--quota {text!r}: expected REGION=MIN or REGION=MIN:MAX")
    members = tuple(i for i, reg in enumerate(layout.regions) if reg == name)
    if not members:
        known = ", ".join(sorted(set(layout.regions)))
        raise CommandError(f"--quota: no region {name!r} in layout {layout.name!r} ({known})")
    lo, _, hi = counts.partition(":")
    try:
        mn = int(lo)
        mx = int(hi) if hi.strip() else None
    except ValueError:
        raise CommandError(f"--quota {text!r}: MIN and MAX must be integers") from None
    return RegionQuota(name, members, mn, mx)


def constraints_from_args(
    args: argparse.Namespace, layout: Layout, rest_positions_mm: Any
) -> SelectionConstraints | None:
    """One constraint object from the options (None when nothing is constrained)."""
    include = _markers(layout, args.include, "--include")
    exclude = _markers(layout, args.exclude, "--exclude")
    quotas = tuple(_quota(layout, q) for q in args.quota)
    spacing = float(args.min_spacing_mm)
    if not spacing >= 0.0:
        raise CommandError(f"--min-spacing-mm must be >= 0, got {args.min_spacing_mm}")
    costs = None
    if args.cost or args.max_cost is not None:
        if args.max_cost is None:
            raise CommandError("--cost needs --max-cost (the budget the costs count against)")
        costs = np.full(layout.n_markers, float(args.default_cost))
        for item in ",".join(args.cost).split(","):
            if not item.strip():
                continue
            who, sep, val = item.partition("=")
            if not sep:
                raise CommandError(f"--cost {item!r}: expected MARKER=COST")
            (idx,) = _markers(layout, who, "--cost")
            try:
                costs[idx] = float(val)
            except ValueError:
                raise CommandError(f"--cost {item!r}: COST must be a number") from None
    if not (include or exclude or quotas or spacing > 0 or costs is not None):
        return None
    return SelectionConstraints(
        include=include, exclude=exclude, quotas=quotas, min_spacing_mm=spacing,
        positions_mm=np.asarray(rest_positions_mm, dtype=np.float64) if spacing > 0 else None,
        costs=costs, max_cost=None if args.max_cost is None else float(args.max_cost),
    )
