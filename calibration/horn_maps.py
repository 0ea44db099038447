"""The constant linear maps of Horn's method, built from their formulas.

Horn's key matrix is linear in the cross-covariance, a rotation is a
quadratic form in its quaternion, and ``4 q q^T`` is affine in the rotation
(Shepperd 1978). :mod:`facestream.calibration.kabsch` applies these as
matrix products over stacks of frames; building them here, by evaluating the
formulas on basis vectors, keeps each formula written once.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

__all__ = ["KEY_MAP", "OUTER_MAP", "OUTER_OFFSET", "ROTATION_T_MAP", "key_matrix", "rotation_of"]

FloatArray = NDArray[np.float64]
T = TypeVar("T", float, FloatArray)


def key_matrix(s: FloatArray) -> FloatArray:
    """Horn's 4 x 4 key matrix of a cross-covariance ``s[i, j] = sum a_i b_j``."""
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = s
    return np.array(
        [
            [xx + yy + zz, yz - zy, zx - xz, xy - yx],
            [yz - zy, xx - yy - zz, xy + yx, zx + xz],
            [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
            [xy - yx, zx + xz, yz + zy, -xx - yy + zz],
        ]
    )


def rotation_of(w: T, x: T, y: T, z: T) -> tuple[T, T, T, T, T, T, T, T, T]:
    """The rotation of a unit quaternion ``(w, x, y, z)``, row-major: a quadratic form in q.

    The one place the formula is written. Python floats give floats (the
    scalar solver, :mod:`facestream.calibration.rigid_qcp`, pays one call);
    arrays of shape (N,) give arrays (the stacks of
    :func:`facestream.calibration.kabsch.rotations_of_quaternions`).

    Returns
    -------
    tuple of 9
        ``r00, r01, r02, r10, r11, r12, r20, r21, r22``.

    Examples
    --------
    >>> rotation_of(0.0, 0.0, 0.0, 1.0)  # a half turn about z
    (-1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 1.0)
    """
    ww, xx, yy, zz = w * w, x * x, y * y, z * z
    return (
        ww + xx - yy - zz, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), ww - xx + yy - zz, 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), ww - xx - yy + zz,
    )  # fmt: skip


def _outer_of_rotation(r: FloatArray) -> FloatArray:
    """``4 q q^T`` of a rotation ``r = R(q)``: affine in r (Shepperd 1978)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
    return np.array(
        [
            [1 + r00 + r11 + r22, r21 - r12, r02 - r20, r10 - r01],
            [r21 - r12, 1 + r00 - r11 - r22, r01 + r10, r02 + r20],
            [r02 - r20, r01 + r10, 1 - r00 + r11 - r22, r12 + r21],
            [r10 - r01, r02 + r20, r12 + r21, 1 - r00 - r11 + r22],
        ]
    )


def _affine_map(f: Callable[[FloatArray], FloatArray]) -> tuple[FloatArray, FloatArray]:
    """``(A, c)`` with ``f(x).ravel() == x.ravel() @ A + c`` for an affine f of a 3 x 3 x."""
    c = f(np.zeros((3, 3))).ravel()
    rows = [f(np.eye(9)[i].reshape(3, 3)).ravel() - c for i in range(9)]
    return np.array(rows), c


def _quadratic_map(f: Callable[[FloatArray], FloatArray]) -> FloatArray:
    """``B`` with ``f(q).ravel() == np.outer(q, q).ravel() @ B`` for a quadratic form f."""
    e = np.eye(4)
    rows = [
        0.5 * (f(e[a] + e[b]) - f(e[a]) - f(e[b])) if a != b else f(e[a])
        for a in range(4)
        for b in range(4)
    ]
    return np.array([r.ravel() for r in rows])


# H (flattened, 9) -> K (16); q ⊗ q (16) -> R^T (9); R (9) -> 4 q q^T (16).
KEY_MAP, _ = _affine_map(key_matrix)
ROTATION_T_MAP = _quadratic_map(lambda q: np.array(rotation_of(*q)).reshape(3, 3).T)
OUTER_MAP, OUTER_OFFSET = _affine_map(_outer_of_rotation)
