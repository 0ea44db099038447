"""Rigid alignment of marker sets (the Kabsch / Umeyama solution, no scaling).

Facial markers recorded in lab coordinates move with the head. To express
them in head coordinates, a few head-fixed markers (forehead, temples, nose
bridge) are aligned, frame by frame, to their reference positions by the
rotation ``R`` and translation ``t`` minimising the weighted sum of squared
distances ``sum_i w_i |R s_i + t - d_i|^2``. The closed-form solution centres
both sets on their weighted centroids, takes the SVD of the weighted
cross-covariance ``H = sum_i w_i (s_i - s̄)(d_i - d̄)^T = U S V^T`` and sets
``R = V diag(1, 1, det(V U^T)) U^T`` so that ``R`` is a proper rotation
(never a reflection), then ``t = d̄ - R s̄`` (Kabsch 1976; Umeyama 1991).

This module imports numpy only: the online service uses it too.
``fit_rigid`` fits one set; ``fit_rigid_frames`` fits many frames at once
with one batched SVD, treating NaN markers as absent in that frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["RigidTransform", "KabschError", "fit_rigid", "fit_rigid_frames"]

# Relative size of the second singular value of the centred point cloud below
# which the points are considered collinear: the rotation about that line is
# then undetermined.
_COLLINEAR_RTOL = 1e-9


class KabschError(ValueError):
    """The point sets cannot determine a rigid transform (too few, collinear, NaN)."""


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """A proper rigid motion ``x -> rotation @ x + translation_mm``.

    Parameters
    ----------
    rotation : ndarray, shape (3, 3)
        Orthonormal matrix with determinant +1.
    translation_mm : ndarray, shape (3,)
        Translation, mm.
    rms_mm : float
        Root-mean-square residual of the fit that produced it (0 when built
        by hand), mm.

    Examples
    --------
    >>> import numpy as np
    >>> t = RigidTransform(np.eye(3), np.array([1.0, 0.0, 0.0]))
    >>> t.apply(np.zeros(3)).tolist()
    [1.0, 0.0, 0.0]
    """

    rotation: NDArray[np.float64]
    translation_mm: NDArray[np.float64]
    rms_mm: float = 0.0

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation_mm, dtype=np.float64)
        if r.shape != (3, 3) or t.shape != (3,):
            raise KabschError(
                f"rotation must be (3, 3) and translation (3,), got {r.shape}, {t.shape}"
            )
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise KabschError("rotation is not a proper orthonormal matrix")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation_mm", t)

    def apply(self, points_mm: ArrayLike) -> NDArray[np.float64]:
        """Transform points.

        Parameters
        ----------
        points_mm : array_like, shape (..., 3)

        Returns
        -------
        ndarray, shape (..., 3)
        """
        p = np.asarray(points_mm, dtype=np.float64)
        out: NDArray[np.float64] = p @ self.rotation.T + self.translation_mm
        return out

    def inverse(self) -> RigidTransform:
        """The transform undoing this one."""
        r_inv = self.rotation.T
        return RigidTransform(r_inv, -(r_inv @ self.translation_mm), self.rms_mm)

    def compose(self, first: RigidTransform) -> RigidTransform:
        """The transform applying ``first`` and then ``self``."""
        return RigidTransform(
            self.rotation @ first.rotation,
            self.rotation @ first.translation_mm + self.translation_mm,
        )

    def as_quaternion(self) -> NDArray[np.float64]:
        """The rotation as a unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

        Returns
        -------
        ndarray, shape (4,)
        """
        return _matrix_to_quaternion(self.rotation)


def _matrix_to_quaternion(r: NDArray[np.float64]) -> NDArray[np.float64]:
    # Shepperd's method: pick the largest of the four squared components as
    # the pivot, so that no division by a near-zero number happens.
    tr = float(np.trace(r))
    diag = (tr, r[0, 0], r[1, 1], r[2, 2])
    k = int(np.argmax(diag))
    if k == 0:
        s = np.sqrt(1.0 + tr) * 2.0
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif k == 1:
        s = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2.0
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif k == 2:
        s = np.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2.0
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2.0
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q, dtype=np.float64)
    qa /= np.linalg.norm(qa)
    if qa[0] < 0:
        qa = -qa
    return qa


def fit_rigid(
    source_mm: ArrayLike, target_mm: ArrayLike, weights: ArrayLike | None = None
) -> RigidTransform:
    """Best rigid transform mapping ``source_mm`` onto ``target_mm``.

    Parameters
    ----------
    source_mm : array_like, shape (m, 3)
        Points to move, mm.
    target_mm : array_like, shape (m, 3)
        Where they should go, mm (same order).
    weights : array_like, shape (m,), optional
        Non-negative weight of each point; default all ones.

    Returns
    -------
    RigidTransform
        Minimising ``sum_i w_i |R source_i + t - target_i|^2``; ``rms_mm`` is
        the weighted RMS distance after alignment.

    Raises
    ------
    KabschError
        Fewer than 3 points with positive weight, NaN coordinates, mismatched
        shapes, or collinear points.

    Examples
    --------
    >>> import numpy as np
    >>> src = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> fit = fit_rigid(src, src + [5.0, 0, 0])
    >>> np.round(fit.translation_mm, 6).tolist()
    [5.0, 0.0, 0.0]
    """
    src = np.asarray(source_mm, dtype=np.float64)
    dst = np.asarray(target_mm, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise KabschError(f"source and target must both be (m, 3); got {src.shape} and {dst.shape}")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(src),) or np.any(w < 0) or not np.all(np.isfinite(w)):
        raise KabschError("weights must be finite, non-negative and one per point")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise KabschError("source or target contains NaN/inf; drop those points first")
    if np.count_nonzero(w) < 3:
        raise KabschError(f"need at least 3 points with positive weight, got {np.count_nonzero(w)}")
    r, t, rms, ok = _solve(src[None], dst[None], w[None])
    if not ok[0]:
        raise KabschError("points are collinear: the rotation about their line is undetermined")
    return RigidTransform(r[0], t[0], float(rms[0]))


def fit_rigid_frames(
    source_mm: ArrayLike, target_mm: ArrayLike, weights: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Fit one rigid transform per frame with a single batched SVD.

    Parameters
    ----------
    source_mm : array_like, shape (n_frames, m, 3)
        Per-frame points (for example head markers in lab coordinates); NaN
        marks a point absent in that frame.
    target_mm : array_like, shape (m, 3) or (n_frames, m, 3)
        Reference positions, mm.
    weights : array_like, shape (m,), optional
        Per-point weights, default ones.

    Returns
    -------
    rotations : ndarray, shape (n_frames, 3, 3)
    translations_mm : ndarray, shape (n_frames, 3)
    rms_mm : ndarray, shape (n_frames,)
        Weighted RMS residual per frame. Frames with fewer than 3 valid,
        non-collinear points get NaN in all three outputs.
    """
    src = np.asarray(source_mm, dtype=np.float64)
    if src.ndim != 3 or src.shape[2] != 3:
        raise KabschError(f"source must be (n_frames, m, 3); got {src.shape}")
    dst = np.broadcast_to(np.asarray(target_mm, dtype=np.float64), src.shape)
    w0 = np.ones(src.shape[1]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w0.shape != (src.shape[1],) or np.any(w0 < 0):
        raise KabschError("weights must be non-negative and one per point")
    valid = np.all(np.isfinite(src), axis=2) & np.all(np.isfinite(dst), axis=2)
    w = np.where(valid, w0[None, :], 0.0)
    r, t, rms, ok = _solve(
        np.where(valid[..., None], src, 0.0), np.where(valid[..., None], dst, 0.0), w
    )
    ok &= np.count_nonzero(w, axis=1) >= 3
    r[~ok] = np.nan
    t[~ok] = np.nan
    rms[~ok] = np.nan
    return r, t, rms


def _solve(
    src: NDArray[np.float64], dst: NDArray[np.float64], w: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Batched weighted Kabsch on (F, m, 3) arrays; w is (F, m), zero = absent."""
    wsum = np.maximum(w.sum(axis=1), np.finfo(float).tiny)
    cs = np.einsum("fm,fmk->fk", w, src) / wsum[:, None]
    cd = np.einsum("fm,fmk->fk", w, dst) / wsum[:, None]
    s0 = src - cs[:, None, :]
    d0 = dst - cd[:, None, :]
    h = np.einsum("fm,fmi,fmj->fij", w, s0, d0)
    u, _, vt = np.linalg.svd(h)
    v = np.swapaxes(vt, 1, 2)
    det = np.linalg.det(v @ np.swapaxes(u, 1, 2))
    d = np.ones((len(src), 3))
    d[:, 2] = np.sign(det)
    d[d[:, 2] == 0, 2] = 1.0
    r = np.einsum("fij,fj,fkj->fik", v, d, u)
    t = cd - np.einsum("fij,fj->fi", r, cs)
    resid = np.einsum("fij,fmj->fmi", r, src) + t[:, None, :] - dst
    rms = np.sqrt(np.einsum("fm,fm->f", w, np.sum(resid**2, axis=2)) / wsum)
    # Collinearity: the centred source cloud must span at least a plane.
    sv = np.linalg.svd(np.sqrt(w)[..., None] * s0, compute_uv=False)
    ok = sv[:, 1] > _COLLINEAR_RTOL * np.maximum(sv[:, 0], np.finfo(float).tiny)
    ok &= sv[:, 0] > 0
    return r, t, rms, ok
