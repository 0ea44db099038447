"""Constraints on a marker subset, shared by every selector.

A lab rarely wants the unconstrained best k markers. It may need some markers
whatever happens (a marker already glued, one the tracker needs), have lost
others, want at least one marker on each eyelid, keep selected markers far
enough apart that the tracker does not swap their labels, or pay more for
some markers than others. :class:`SelectionConstraints` states all of these
once, and the one object is passed to every selector of
:mod:`facestream.calibration.selection` (``constraints=``):

``include``        column indices that must be selected;
``exclude``        column indices that must not be selected;
``quotas``         per region (a set of columns), at least ``min_count`` and at
                   most ``max_count`` selected (:class:`RegionQuota`);
``min_spacing_mm`` every two selected markers at least this far apart at rest
                   (``positions_mm``, the rest pose);
``costs``          a cost per marker, with ``max_cost`` the largest total cost of
                   a selection.

How the selectors use it. Every selector grows, swaps or shrinks a subset;
each step is allowed only if the subset can still be completed to a feasible
k-subset. :meth:`SelectionConstraints.candidates` drops the columns that
conflict with a partial subset (too close, region full, too expensive), and
:meth:`SelectionConstraints.can_complete` answers the completion question
exactly, by a depth-first search with the quota and cost counts as cuts
(n = 57 markers: microseconds to milliseconds). The certified search
(:mod:`facestream.calibration.selection_optimal`) uses the same two calls
to cut branches, so its optimum is the optimum over the feasible subsets.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from facestream.calibration.selection_factor import FloatArray, SelectionError

__all__ = ["RegionQuota", "SelectionConstraints", "pick", "pick_or_raise"]


@dataclass(frozen=True)
class RegionQuota:
    """At least ``min_count`` and at most ``max_count`` selected in a region.

    Parameters
    ----------
    name : str
        The region's name (for messages), e.g. ``"left_eyelid"``.
    members : tuple of int
        Column indices (0-based, layout order) of the region's markers.
    min_count : int
        Fewest selected markers in the region (default 1).
    max_count : int or None
        Most selected markers in the region (None: no upper limit).
    """

    name: str
    members: tuple[int, ...]
    min_count: int = 1
    max_count: int | None = None

    def __post_init__(self) -> None:
        if self.min_count < 0:
            raise SelectionError(f"quota {self.name}: min_count must be >= 0")
        if self.max_count is not None and self.max_count < self.min_count:
            raise SelectionError(
                f"quota {self.name}: max_count {self.max_count} < min_count {self.min_count}"
            )
        if self.min_count > len(self.members):
            raise SelectionError(
                f"quota {self.name}: at least {self.min_count} of its "
                f"{len(self.members)} marker(s) cannot be selected"
            )


@dataclass(frozen=True, eq=False)
class SelectionConstraints:
    """What a selected subset must satisfy (see the module docstring).

    Parameters
    ----------
    include, exclude : tuple of int
        Column indices (0-based, layout order) that must / must not be selected.
    quotas : tuple of RegionQuota
    min_spacing_mm : float
        Smallest distance between two selected markers at rest, mm (0: none).
    positions_mm : ndarray, shape (n, 3), optional
        Rest positions, mm; required when ``min_spacing_mm > 0``.
    costs : ndarray, shape (n,), optional
        Cost of each marker (any unit); required with ``max_cost``.
    max_cost : float, optional
        Largest total cost of the selected markers.
    """

    include: tuple[int, ...] = ()
    exclude: tuple[int, ...] = ()
    quotas: tuple[RegionQuota, ...] = ()
    min_spacing_mm: float = 0.0
    positions_mm: FloatArray | None = None
    costs: FloatArray | None = None
    max_cost: float | None = None
    _close: dict[int, np.ndarray] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "include", tuple(int(i) for i in self.include))
        object.__setattr__(self, "exclude", tuple(int(i) for i in self.exclude))
        object.__setattr__(self, "quotas", tuple(self.quotas))
        both = sorted(set(self.include) & set(self.exclude))
        if both:
            raise SelectionError(f"column(s) {both} are both included and excluded")
        if len(set(self.include)) != len(self.include):
            raise SelectionError("a column is included twice")
        if not self.min_spacing_mm >= 0.0:
            raise SelectionError(f"min_spacing_mm must be >= 0, got {self.min_spacing_mm}")
        if self.min_spacing_mm > 0 and self.positions_mm is None:
            raise SelectionError("a minimum spacing needs the markers' rest positions")
        if (self.costs is None) != (self.max_cost is None):
            raise SelectionError("per-marker costs need a max_cost, and max_cost needs costs")
        if self.costs is not None:
            c = np.asarray(self.costs, dtype=np.float64)
            if c.ndim != 1 or not np.all(np.isfinite(c)) or np.any(c < 0):
                raise SelectionError("costs must be a 1-D array of finite values >= 0")
            object.__setattr__(self, "costs", c)
        if self.positions_mm is not None:
            p = np.asarray(self.positions_mm, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
                raise SelectionError("positions_mm must be a finite (n, 3) array")
            object.__setattr__(self, "positions_mm", p)

    def as_dict(self, ids: Sequence[int] | None = None) -> dict[str, object]:
        """JSON-ready description; markers as layout ``ids`` when given, else indices."""

        def name(i: int) -> int:
            return int(ids[i]) if ids is not None else int(i)

        out: dict[str, object] = {
            "include": [name(i) for i in self.include],
            "exclude": [name(i) for i in self.exclude],
            "quotas": [
                {"region": q.name, "min": q.min_count, "max": q.max_count} for q in self.quotas
            ],
            "min_spacing_mm": float(self.min_spacing_mm),
        }
        if self.costs is not None:
            out["costs"] = {str(name(i)): float(c) for i, c in enumerate(self.costs)}
            out["max_cost"] = self.max_cost
        return out

    # ------------------------------------------------------------------ queries

    @property
    def trivial(self) -> bool:
        """True when nothing is constrained (selectors take their plain path)."""
        return not (
            self.include
            or self.exclude
            or self.quotas
            or self.min_spacing_mm > 0
            or self.costs is not None
        )

    def _too_close(self, n: int) -> np.ndarray:
        """(n, n) boolean: markers i, j closer than the minimum spacing (i != j)."""
        if n in self._close:
            return self._close[n]
        close = np.zeros((n, n), dtype=bool)
        if self.min_spacing_mm > 0 and self.positions_mm is not None:
            p = self.positions_mm
            d = np.sqrt(np.sum((p[:, None, :] - p[None, :, :]) ** 2, axis=-1))
            close = d < self.min_spacing_mm
            np.fill_diagonal(close, False)
        self._close[n] = close
        return close

    def check(self, n: int, k: int) -> None:
        """Raise :class:`SelectionError` unless some k of n columns satisfy everything."""
        for what, idx in (("included", self.include), ("excluded", self.exclude)):
            bad = [i for i in idx if not 0 <= i < n]
            if bad:
                raise SelectionError(f"{what} column(s) {bad} out of range 0..{n - 1}")
        for q in self.quotas:
            bad = [i for i in q.members if not 0 <= i < n]
            if bad:
                raise SelectionError(f"quota {q.name}: column(s) {bad} out of range 0..{n - 1}")
        for arr, what in ((self.positions_mm, "positions_mm"), (self.costs, "costs")):
            if arr is not None and arr.shape[0] != n:
                raise SelectionError(f"{what} has {arr.shape[0]} rows for {n} markers")
        if len(self.include) > k:
            raise SelectionError(f"{len(self.include)} included markers do not fit in k={k}")
        if not self.feasible_partial(self.include, n):
            raise SelectionError(
                "the included markers break a constraint themselves "
                "(spacing, region maximum or cost)"
            )
        need = sum(q.min_count for q in self.quotas)
        if need > k and _disjoint(self.quotas):
            raise SelectionError(f"the region quotas need {need} markers, more than k={k}")
        if not self.can_complete(self.include, self.allowed(n), k, n):
            raise SelectionError(
                f"no {k} markers satisfy the constraints together (include, exclude, "
                "region quotas, spacing and cost)"
            )

    def allowed(self, n: int) -> list[int]:
        """All columns that may be selected (not excluded), in index order."""
        ex = set(self.exclude)
        return [j for j in range(n) if j not in ex]

    def feasible_partial(self, s: Sequence[int], n: int) -> bool:
        """True if the columns ``s`` break no spacing, region maximum or cost limit."""
        s = list(s)
        if set(s) & set(self.exclude):
            return False
        if self.min_spacing_mm > 0 and len(s) > 1:
            close = self._too_close(n)
            if np.any(close[np.ix_(s, s)]):
                return False
        ss = set(s)
        for q in self.quotas:
            if q.max_count is not None and len(ss.intersection(q.members)) > q.max_count:
                return False
        over = (
            self.costs is not None
            and self.max_cost is not None
            and (float(np.sum(self.costs[s])) > self.max_cost * (1 + 1e-12))
        )
        return not over

    def feasible(self, s: Sequence[int], n: int) -> bool:
        """True if the complete subset ``s`` satisfies every constraint."""
        ss = set(int(i) for i in s)
        if not set(self.include) <= ss:
            return False
        if any(len(ss.intersection(q.members)) < q.min_count for q in self.quotas):
            return False
        return self.feasible_partial(list(ss), n)

    def candidates(self, s: Sequence[int], pool: Iterable[int], n: int) -> list[int]:
        """The columns of ``pool`` that can join ``s`` without breaking a limit."""
        ss = set(int(i) for i in s)
        ex = set(self.exclude)
        out = [int(j) for j in pool if j not in ss and j not in ex]
        if self.min_spacing_mm > 0 and ss:
            close = self._too_close(n)
            near = np.any(close[list(ss)], axis=0)
            out = [j for j in out if not near[j]]
        for q in self.quotas:
            if q.max_count is not None and len(ss.intersection(q.members)) >= q.max_count:
                mem = set(q.members)
                out = [j for j in out if j not in mem]
        if self.costs is not None and self.max_cost is not None:
            left = (
                self.max_cost * (1 + 1e-12) - float(np.sum(self.costs[list(ss)]))
                if ss
                else self.max_cost * (1 + 1e-12)
            )
            out = [j for j in out if self.costs[j] <= left]
        return out

    def can_complete(self, s: Sequence[int], pool: Iterable[int], k: int, n: int) -> bool:
        """True if some superset of ``s`` of size k, within ``s`` + ``pool``, is feasible.

        Exact: a depth-first search over the pool, cut by the region minima
        (enough candidates left in each region, no more deficits than slots)
        and the cost (the cheapest completion within budget).
        """
        s = [int(i) for i in s]
        pool_l = [int(j) for j in pool]
        if self.trivial:
            return len(s) <= k <= len(s) + len(set(pool_l) - set(s))
        if not set(self.include) <= set(s) | set(pool_l):
            return False
        # The included columns go in first: every completion contains them.
        rest_inc = [i for i in self.include if i not in s]
        if rest_inc:
            if not self.feasible_partial(s + rest_inc, n):
                return False
            s = s + rest_inc
        if len(s) > k:
            return False
        cands = self.candidates(s, pool_l, n)
        close = self._too_close(n)
        budget = [0]  # node count: a pathological spacing graph must not hang a selector
        return self._dfs(s, cands, k, n, close, budget)

    def _dfs(
        self, s: list[int], cands: list[int], k: int, n: int, close: np.ndarray, budget: list[int]
    ) -> bool:
        budget[0] += 1
        if budget[0] > 200_000:
            raise SelectionError(
                "the constraints are too intricate to check (spacing graph "
                "search over 200000 nodes); relax --min-spacing-mm"
            )
        need = k - len(s)
        if need == 0:
            return self.feasible(s, n)
        if len(cands) < need:
            return False
        ss = set(s)
        deficit = 0
        urgent: list[int] | None = None
        for q in self.quotas:
            d = q.min_count - len(ss.intersection(q.members))
            if d > 0:
                inside = [j for j in cands if j in set(q.members)]
                if len(inside) < d:
                    return False
                deficit += d
                if urgent is None or len(inside) < len(urgent):
                    urgent = inside
        if deficit > need and _disjoint(self.quotas):
            return False
        if self.costs is not None and self.max_cost is not None:
            spent = float(np.sum(self.costs[s])) if s else 0.0
            cheapest = float(np.sum(np.sort(self.costs[cands])[:need]))
            if spent + cheapest > self.max_cost * (1 + 1e-12):
                return False
        # Branch on a column of the most constrained unmet region first (it must
        # take one of them), else on any candidate; excluding a column passes it on.
        order = urgent if urgent is not None else cands
        for j in order:
            t = s + [j]
            nxt = [c for c in cands if c != j and not close[j, c]]
            nxt = self.candidates(t, nxt, n)
            if self._dfs(t, nxt, k, n, close, budget):
                return True
            # Every completion that holds j has been tried: pass j on.
            cands = [c for c in cands if c != j]
            if len(cands) < need:
                return False
        return False


def _disjoint(quotas: Sequence[RegionQuota]) -> bool:
    seen: set[int] = set()
    for q in quotas:
        if seen & set(q.members):
            return False
        seen |= set(q.members)
    return True


def pick(
    cons: SelectionConstraints, s: Sequence[int], ranked: Iterable[int], k: int, n: int
) -> int | None:
    """The first column of ``ranked`` (best first) after which ``s`` can still be completed."""
    s = [int(i) for i in s]
    allowed = cons.allowed(n)
    for j in cons.candidates(s, ranked, n):
        t = [*s, j]
        ts = set(t)
        if cons.can_complete(t, [c for c in allowed if c not in ts], k, n):
            return j
    return None


def pick_or_raise(
    cons: SelectionConstraints, s: Sequence[int], ranked: Iterable[int], k: int, n: int
) -> int:
    """:func:`pick`, raising :class:`SelectionError` when no column fits."""
    j = pick(cons, s, ranked, k, n)
    if j is None:
        raise SelectionError(f"no marker can be added to {sorted(s)} within the constraints")
    return j
