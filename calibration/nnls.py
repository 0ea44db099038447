"""Non-negative least squares on the normal equations, begun from a guess: the rig's solve.

:class:`GramNnls` solves ::

    minimise  w^T G w - 2 c^T w   subject to  w >= 0,  w_i = 0 outside ``allowed``

for a fixed positive definite ``G`` (S x S) and a new ``c`` each call: the
NNLS ``min ||B w - d||^2`` with ``G = B^T B`` (plus any ridge) and
``c = B^T d``, written through ``G`` so that a frame costs products of S x S
matrices however tall ``B`` is. ``G`` positive definite makes the optimum
unique, so every method below returns the same ``w`` (to rounding); they
differ only in how many small solves they take to find it.

How. An active-set method is a guess of which weights are positive (the
*free* set ``F``): its optimum is ``w_F = G_FF^-1 c_F``, 0 elsewhere, and it
is the answer when the KKT conditions hold: ``w_F > 0`` and the multiplier
``lambda = G w - c`` is ``>= 0`` off ``F``. A call starts from ``guess``,
or without one from the weights positive in the unconstrained optimum
``G^-1 c`` (one product with the inverse, formed once), and:

1. The primal-dual active set method (Hintermüller, Ito and Kunisch, SIAM
   J. Optim. 13(3), 2002: a semismooth Newton method) repeats
   ``F <- {i in F: w_i > 0} | {i not in F: lambda_i < 0}``, moving every
   wrong shape at once; when ``F`` repeats, the KKT conditions hold. On the
   synthetic talker's speech (about 24 positive weights of 43) this takes 4
   solves from the unconstrained start (median); from the frame before's
   free set it takes as many, as about 10 of the small weights change sign
   from frame to frame in the marker noise.
2. It can cycle (0.5 % of those frames): after :data:`PDAS_ITERATIONS`
   solves, Lawson and Hanson's active-set method (*Solving Least Squares
   Problems*, 1974, ch. 23) takes over from the last free set: one shape in
   or a step back at a time, the objective falling at every step, so it
   ends.
3. A numerically singular block or Lawson and Hanson's iteration limit
   (scipy's, ``3 S``) hands the problem to scipy's ``nnls``, begun empty, on
   ``L^T w ~ L^-1 c`` (``G = L L^T``): the same objective.

scipy's ``nnls`` itself, Lawson and Hanson's method in C begun empty, takes
one step for each positive weight (about 24), each a new QR solve.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cholesky, solve_triangular
from scipy.linalg.lapack import dposv
from scipy.optimize import nnls

__all__ = ["PDAS_ITERATIONS", "GramNnls"]

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

PDAS_ITERATIONS = 10
"""Solves of the primal-dual step before Lawson and Hanson's method takes over."""


class GramNnls:
    """The NNLS of one positive definite ``G``, for any ``c`` (module docstring).

    Parameters
    ----------
    gram : ndarray, shape (S, S)
        ``G``, symmetric positive definite (units: those of ``c`` per unit weight).
    min_pivot_ratio : float
        Smallest allowed ratio of Cholesky pivots, smallest to largest.

    Raises
    ------
    numpy.linalg.LinAlgError
        ``G`` is not positive definite, or a pivot is below ``min_pivot_ratio``
        of the largest (a column dependent on the others).
    """

    def __init__(self, gram: FloatArray, *, min_pivot_ratio: float = 1e-7) -> None:
        g = np.ascontiguousarray(gram, dtype=np.float64)
        lower = cholesky(g, lower=True)  # raises LinAlgError when not positive definite
        pivots = np.abs(np.diag(lower))
        if pivots.min() <= min_pivot_ratio * pivots.max():
            raise np.linalg.LinAlgError("dependent columns")
        self.gram = g
        self._inverse = solve_triangular(
            lower.T, solve_triangular(lower, np.eye(len(g)), lower=True), lower=False
        )  # G^-1, for the unconstrained start
        self._lower = lower  # L, for the cold solve
        self._upper = np.ascontiguousarray(lower.T)  # L^T
        # |lambda_i| below this is rounding: (G w)_i sums terms up to
        # sqrt(G_ii G_max) |w_j|, each exact to 1e-16 of itself.
        diag = np.diag(g)
        self.tol = 1e-11 * np.sqrt(diag * diag.max())
        self._neg_tol = -self.tol

    @property
    def n(self) -> int:
        return int(self.gram.shape[0])

    def solve(
        self, c: FloatArray, allowed: BoolArray, guess: BoolArray | None = None
    ) -> FloatArray:
        """The optimum ``w`` (S,), >= 0, zero outside ``allowed``.

        Parameters
        ----------
        c : ndarray, shape (S,)
        allowed : ndarray of bool, shape (S,)
            The weights that may be positive.
        guess : ndarray of bool, shape (S,), optional
            The weights guessed positive; default those of ``G^-1 c``. Any
            guess gives the same answer, a good one in fewer solves.

        Raises
        ------
        ValueError
            ``c`` holds a NaN or an infinity, named by index. Without the
            check such a ``c`` gave weights silently (all 0 for a NaN), where
            scipy's ``nnls`` raised.
        """
        # One dot product (~0.5 us, a fraction of a percent of a solve) proves
        # every entry finite: a NaN or an infinity in c makes c . c non-finite.
        # Only then are the entries looked at (c . c also overflows for |c| > 1e154).
        if not math.isfinite(c.dot(c)) and not np.isfinite(c).all():
            raise ValueError(_not_finite(c))
        free = (self._inverse @ c > 0.0) if guess is None else guess.copy()
        free &= allowed
        gram = self.gram
        entry = c + self._neg_tol  # G x below this: a multiplier below -tol
        x = np.zeros(self.n)
        for _ in range(PDAS_ITERATIONS):  # step 1
            if not self._optimum_on(free, c, x):
                return self._cold(c, allowed)
            # In: the others whose multiplier G x - c is negative; out: the free
            # ones not positive (x is 0 off the free set).
            enter = gram @ x < entry
            enter &= allowed
            enter &= ~free
            new = x > 0.0
            new |= enter
            if new.tobytes() == free.tobytes():
                return x  # the KKT conditions hold
            free = new
        return self._lawson_hanson(c, allowed, free & (x > 0.0))

    def _optimum_on(self, free: BoolArray, c: FloatArray, out: FloatArray) -> bool:
        """``out`` := ``G_FF^-1 c_F`` on ``free``, 0 elsewhere; False if LAPACK finds no factor."""
        out[:] = 0.0
        idx = free.nonzero()[0]
        if idx.size:
            # LAPACK's posv directly: a third of np.linalg.solve's cost at this size.
            _, z, info = dposv(self.gram.take(idx, 0).take(idx, 1), c[idx])
            if info:
                return False
            out[idx] = z
        return True

    def _lawson_hanson(self, c: FloatArray, allowed: BoolArray, start: BoolArray) -> FloatArray:
        """Step 2: Lawson and Hanson's method from the free set ``start``."""
        free = start.copy()
        x = np.zeros(self.n)
        while True:  # the start's optimum, shrunk until positive: a feasible start
            if not self._optimum_on(free, c, x):
                return self._cold(c, allowed)
            if (x[free] > 0.0).all():
                break
            free &= x > 0.0
        z = np.zeros(self.n)
        for _ in range(3 * self.n):
            grad = c - self.gram @ x - self.tol  # minus half the gradient, less rounding
            grad[free | ~allowed] = -np.inf
            j = int(np.argmax(grad))
            if grad[j] <= 0.0:
                return x  # the KKT conditions hold
            free[j] = True
            while True:  # step back along x -> z until every free weight is positive
                if not self._optimum_on(free, c, z):
                    return self._cold(c, allowed)
                bad = free & (z <= 0.0)
                if not bad.any():
                    x, z = z, x
                    break
                ratios = np.full(self.n, np.inf)
                ratios[bad] = x[bad] / (x[bad] - z[bad])
                first = int(np.argmin(ratios))
                x += ratios[first] * (z - x)
                free[first] = False  # the one that reached 0 first
                free &= x > 0.0
                x[~free] = 0.0
        return self._cold(c, allowed)

    def _cold(self, c: FloatArray, allowed: BoolArray) -> FloatArray:
        """Step 3: scipy's ``nnls`` on ``L^T w ~ L^-1 c`` (the same objective)."""
        rhs = solve_triangular(self._lower, c, lower=True, check_finite=False)
        w = np.zeros(self.n)
        w[allowed] = nnls(self._upper[:, allowed], rhs)[0]
        return w


def _not_finite(c: FloatArray) -> str:
    """Which entries of ``c`` are not finite, for the error."""
    bad = np.flatnonzero(~np.isfinite(c))
    shown = ", ".join(f"c[{i}] = {c[i]}" for i in bad[:5])
    more = f" and {bad.size - 5} more" if bad.size > 5 else ""
    return f"GramNnls.solve: c is not finite: {shown}{more} (of {c.size} entries)"
