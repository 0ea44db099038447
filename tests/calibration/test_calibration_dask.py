"""The scale path beyond one machine (docs/calibration.md, "Beyond one machine").

The same reduction as calibration/gram.py, written as a Dask array
reduction: TSQR on a single column of row blocks, or the Gram, then CPQR on
the small factor. Run with Dask's local scheduler; skipped without dask (the
'scale' extra).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
from facestream.calibration.gram import factor_streamed_gram
from facestream.calibration.selection import select

da = pytest.importorskip("dask.array")


def _face_like_matrix() -> np.ndarray:
    rng = np.random.default_rng(7)
    m, n = 12_000, 20
    return rng.normal(size=(m, 6)) @ rng.normal(size=(6, n)) * 4 + 0.3 * rng.normal(size=(m, n))


def test_dask_tsqr_then_cpqr_gives_the_pivots_of_cpqr_on_a() -> None:
    a = _face_like_matrix()
    # The example of docs/calibration.md: one column of row blocks.
    big = da.from_array(a, chunks=(2_000, a.shape[1]))
    _, r = da.linalg.tsqr(big)
    r_local = np.asarray(r.compute(scheduler="threads"))
    piv = sla.qr(a, mode="r", pivoting=True)[1]
    assert select("cpqr", r_local, a.shape[1]).indices == tuple(int(i) for i in piv)
    np.testing.assert_allclose(r_local.T @ r_local, a.T @ a, rtol=1e-10, atol=1e-8)


def test_dask_gram_reduction_gives_the_same_pivots() -> None:
    a = _face_like_matrix()
    big = da.from_array(a, chunks=(2_000, a.shape[1]))
    gram = np.asarray((big.T @ big).compute(scheduler="threads"))
    piv = sla.qr(a, mode="r", pivoting=True)[1]
    r = factor_streamed_gram(gram)
    assert select("cpqr", r, a.shape[1]).indices == tuple(int(i) for i in piv)
