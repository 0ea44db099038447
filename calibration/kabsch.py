"""Rigid alignment of marker sets: one solver, one degeneracy rule, one quaternion convention.

Facial markers recorded in lab coordinates move with the head. To express
them in head coordinates, a few head-fixed markers (forehead, temples, nose
bridge) are aligned, frame by frame, to their reference positions by the
proper rotation ``R`` and translation ``t`` minimising the weighted sum of
squared distances ``sum_i w_i |R s_i + t - d_i|^2`` (Kabsch 1976; no scaling).

How it is solved
    Both sets are centred on their weighted centroids and the weighted
    cross-covariance ``H = sum_i w_i (s_i - s̄)(d_i - d̄)^T`` (3 x 3) is formed.
    Horn (1987) turns the maximisation of ``trace(R H)`` over rotations into
    the top eigenvector of a symmetric, traceless 4 x 4 "key" matrix ``K``
    built linearly from ``H``: that eigenvector is the unit quaternion of
    ``R``. Unlike the SVD form of Kabsch, a quaternion always gives a proper
    rotation, so no reflection fix is needed; and one stacked ``eigh`` over
    ``(N, 4, 4)`` serves a thousand frames. A stack of one (a live frame) is
    evaluated in scalar arithmetic where the eigen-gap is wide
    (:mod:`facestream.calibration.rigid_qcp`, Theobald's QCP: the same
    eigenvalue and eigenvector, without LAPACK's call overhead) and by the
    same ``eigh`` where it is not, so the rule below is decided by ``eigh``
    wherever it is close. Then ``t = d̄ - R s̄``.

The degeneracy rule (the only one in the project)
    Let ``λ1 >= λ2`` be the two largest eigenvalues of ``K``. In terms of the
    singular values ``σ1 >= σ2 >= σ3`` of ``H`` and ``δ = sign det H`` they are
    ``σ1 + σ2 + δσ3`` and ``σ1 - σ2 - δσ3``, so the relative eigen-gap
    ``(λ1 - λ2) / (λ1 + λ2) = (σ2 + δσ3) / σ1``. The rotation is unique iff
    this gap is positive, and the eigenvector is computed to about
    ``eps / gap``. A frame is fitted (``ok``) iff the gap exceeds
    :data:`DEGENERATE_GAP_RTOL` ``= sqrt(eps) ≈ 1.5e-8``: the rotation then
    keeps at least half of the double-precision digits. For a noise-free
    rigid copy, ``σ_i`` are the squared singular values of the centred source
    cloud, so the rule reads: the cloud's second singular value must exceed
    ``eps**0.25 ≈ 1.2e-4`` of its first (markers 1 µm off a 70 mm line are
    collinear; 10 µm off it are not). Fewer than 3 usable points always fail
    it (``H`` has rank <= 1); the check on the count is explicit all the same.

The quaternion convention
    :func:`quaternions_from_rotations` returns ``(w, x, y, z)`` with
    ``R = R(q)`` as in :func:`solve_rigid`, normalised, and ``w >= 0``; for a
    half-turn (``w == 0``) the first non-zero of ``x, y, z`` is positive. The
    inverse rotation is then ``(w, -x, -y, -z)``.

Where the checks are
    :func:`solve_rigid` is the lean entry point of hot loops: arrays in,
    no validation, vectorised over frames, NaN handled through ``mask``.
    :func:`fit_rigid` (one frame, returns a :class:`RigidTransform`) and
    :func:`fit_rigid_frames` (many frames, NaN = absent) validate their input
    and then call it.

This module imports numpy only: the online service uses it too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from facestream.calibration.horn_maps import (
    KEY_MAP,
    OUTER_MAP,
    OUTER_OFFSET,
    ROTATION_T_MAP,
    rotation_of,
)
from facestream.calibration.rigid_qcp import solve_one
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEGENERATE_GAP_RTOL",
    "KabschError",
    "RigidFits",
    "RigidTransform",
    "fit_rigid",
    "fit_rigid_frames",
    "quaternions_from_rotations",
    "rotations_of_quaternions",
    "solve_rigid",
]

FloatArray = NDArray[np.float64]

DEGENERATE_GAP_RTOL = float(np.sqrt(np.finfo(np.float64).eps))
"""Smallest relative eigen-gap ``(λ1 - λ2) / (λ1 + λ2)`` of Horn's key matrix for a fit."""


class KabschError(ValueError):
    """The point sets cannot determine a rigid transform (too few, collinear, NaN)."""


# lam @ _GAP > 0  <=>  (λ1 - λ2) > rtol (λ1 + λ2), with eigh's ascending order.
_GAP = np.array([0.0, 0.0, -(1.0 + DEGENERATE_GAP_RTOL), 1.0 - DEGENERATE_GAP_RTOL])
_EYE3 = np.eye(3)
_TINY = np.finfo(np.float64).tiny
# The projector of m equally weighted points (see solve_rigid), cached per m
# because building it costs as much as a step of a one-frame solve.
_UNIFORM: dict[int, FloatArray] = {}


def _uniform_projector(m: int) -> FloatArray:
    wn = np.full((1, m), 1.0 / m)
    proj = np.concatenate([(np.eye(m) - wn) * np.sqrt(1.0 / m), wn])[None]
    proj.setflags(write=False)
    _UNIFORM[m] = proj
    return proj


# --------------------------------------------------------------------------
# the solver


class RigidFits(NamedTuple):
    """Per-frame rigid motions ``target ≈ rotation @ source + translation_mm``.

    Attributes
    ----------
    rotation : ndarray, shape (N, 3, 3)
        Proper rotations; the identity where ``ok`` is False.
    translation_mm : ndarray, shape (N, 3)
        Translations, mm; zero where ``ok`` is False.
    rms_mm : ndarray, shape (N,)
        Weighted RMS distance after alignment over the used points, mm;
        NaN where ``ok`` is False.
    ok : ndarray of bool, shape (N,)
        The frame had at least 3 usable points and passed the degeneracy rule
        (:data:`DEGENERATE_GAP_RTOL`).
    quaternion : ndarray, shape (N, 4)
        The rotations as unit quaternions ``(w, x, y, z)`` in the sign
        convention of :func:`quaternions_from_rotations`: Horn's eigenvector
        is the quaternion, so no conversion is paid; ``(1, 0, 0, 0)`` where
        ``ok`` is False.
    """

    rotation: FloatArray
    translation_mm: FloatArray
    rms_mm: FloatArray
    ok: NDArray[np.bool_]
    quaternion: FloatArray


def solve_rigid(
    source_mm: FloatArray,
    target_mm: FloatArray,
    mask: NDArray[np.bool_] | None = None,
    weights: FloatArray | None = None,
) -> RigidFits:
    """Best rigid motion of each frame's source points onto the target (Horn 1987).

    The lean entry point: nothing is validated (:func:`fit_rigid` and
    :func:`fit_rigid_frames` do that at the boundary). One frame is a stack
    of one.

    Parameters
    ----------
    source_mm : ndarray of float64, shape (N, m, 3)
        Points to move, per frame, mm. Must be finite where ``mask`` is True.
    target_mm : ndarray of float64, shape (m, 3) or (N, m, 3)
        Where they should go (same point order), mm. Must be finite where
        ``mask`` is True.
    mask : ndarray of bool, shape (N, m), optional
        True = use this point in this frame. A False point is ignored (its
        coordinates may be NaN): this is how occluded markers are handled,
        with ``mask = np.isfinite(source_mm).all(axis=2)``. Default: all used.
    weights : ndarray of float64, shape (m,) or (N, m), optional
        Non-negative weight of each point (zero = unused); default equal.

    Returns
    -------
    RigidFits
        ``rotation`` (N, 3, 3), ``translation_mm`` (N, 3), ``rms_mm`` (N,) and
        ``ok`` (N,). Where ``ok`` is False (fewer than 3 usable points, or a
        degenerate, e.g. collinear, set) the rotation is the identity, the
        translation zero and the RMS NaN.

    Notes
    -----
    A NaN in a used point makes numpy's ``eigh`` raise
    ``numpy.linalg.LinAlgError``: build ``mask`` from ``np.isfinite``.

    Examples
    --------
    >>> import numpy as np
    >>> src = np.array([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]])
    >>> fits = solve_rigid(src, src[0] + [5.0, 0, 0])
    >>> fits.ok.tolist(), np.round(fits.translation_mm, 6).tolist()
    ([True], [[5.0, 0.0, 0.0]])
    """
    src, dst = source_mm, target_mm
    m = src.shape[1]
    if src.shape[0] == 1 and m >= 3 and weights is None and (mask is None or mask.all()):
        # A stack of one (a live frame): scalar QCP where the eigen-gap is
        # wide, else the stacked eigh below decides (one rule; rigid_qcp).
        one = solve_one(src[0].tolist(), (dst if dst.ndim == 2 else dst[0]).tolist())
        if one is not None:
            rot9, trans3, rms1, quat4 = one
            return RigidFits(
                np.array(rot9).reshape(1, 3, 3),
                np.array((trans3,)),
                np.array((rms1,)),
                _OK_ONE,
                np.array((quat4,)),
            )
    enough: NDArray[np.bool_] | None = None if m >= 3 else np.zeros(src.shape[0], dtype=bool)
    # One (N or 1, m + 1, m) "projector" weights and centres: its first m
    # rows map points x to sqrt(w_i) (x_i - x̄), its last row to the weighted
    # mean x̄ = sum_j w_j x_j (weights normalised to sum to one).
    if weights is None and (mask is None or mask.all()):
        proj = _UNIFORM.get(m)
        if proj is None:
            proj = _uniform_projector(m)
    else:
        w = np.ones(src.shape[:2]) if mask is None else mask.astype(np.float64)
        if weights is not None:
            w = w * weights
        enough = (w > 0.0).sum(axis=1) >= 3
        w = w / np.maximum(w.sum(axis=1, keepdims=True), _TINY)
        if mask is not None:
            keep = mask[..., None]
            src = np.where(keep, src, 0.0)
            dst = np.where(keep, dst, 0.0)
        proj = np.concatenate(
            [(np.eye(m) - w[:, None, :]) * np.sqrt(w)[:, :, None], w[:, None, :]], axis=1
        )
    p_src = proj @ src  # (N, m + 1, 3): sqrt(w_i) (s_i - s̄), then s̄
    p_dst = proj @ dst
    # H = sum_i w_i (s_i - s̄)(d_i - d̄)^T, then Horn's K from it, linearly.
    cov = p_src[:, :m].transpose(0, 2, 1) @ p_dst[:, :m]
    key = (cov.reshape(-1, 9) @ KEY_MAP).reshape(-1, 4, 4)
    lam, vec = np.linalg.eigh(key)
    q = vec[:, :, 3:]  # (N, 4, 1): the eigenvector of the largest eigenvalue
    rot_t = ((q @ q.transpose(0, 2, 1)).reshape(-1, 16) @ ROTATION_T_MAP).reshape(-1, 3, 3)
    # Rows 0..m-1: the weighted residuals sqrt(w_i) (d_i - d̄ - R (s_i - s̄));
    # row m: the translation d̄ - R s̄.
    split = p_dst - p_src @ rot_t
    resid = split[:, :m].reshape(-1, 1, 3 * m)
    rms = np.sqrt((resid @ resid.transpose(0, 2, 1))[:, 0, 0])
    trans = split[:, m]
    ok = lam @ _GAP > 0.0
    if enough is not None:
        ok &= enough
    quat = _canonical_sign(q[:, :, 0])
    if ok.all():
        return RigidFits(rot_t.transpose(0, 2, 1), trans, rms, ok, quat)
    return RigidFits(
        np.where(ok[:, None, None], rot_t.transpose(0, 2, 1), _EYE3),
        np.where(ok[:, None], trans, 0.0),
        np.where(ok, rms, np.nan),
        ok,
        np.where(ok[:, None], quat, _QUAT_IDENTITY),
    )


_QUAT_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_OK_ONE = np.ones(1, dtype=bool)
_OK_ONE.setflags(write=False)


def _canonical_sign(q: FloatArray) -> FloatArray:
    """q and -q are one rotation: pick w > 0 (for a half-turn, the first non-zero of x, y, z)."""
    sign = np.sign(q[:, 0])
    if not sign.all():
        for c in (1, 2, 3):
            sign = np.where(sign == 0.0, np.sign(q[:, c]), sign)
    out: FloatArray = q * sign[:, None]
    return out


def quaternions_from_rotations(rotation: ArrayLike) -> FloatArray:
    """Unit quaternions ``(w, x, y, z)`` of rotation matrices, with ``w >= 0``.

    Shepperd's method, stacked: ``4 q q^T`` is affine in ``R``; its row with
    the largest diagonal entry (``4 q_k^2 >= 1``) is proportional to ``q``, so
    no small number is divided by.

    Parameters
    ----------
    rotation : array_like, shape (..., 3, 3)
        Proper rotations (orthonormal, determinant +1; not checked).

    Returns
    -------
    ndarray, shape (..., 4)
        ``(w, x, y, z)``, unit norm, ``w >= 0``; for a half-turn (``w == 0``
        to rounding) the first non-zero of ``x, y, z`` is positive. The
        inverse rotation's quaternion is ``(w, -x, -y, -z)``.

    Examples
    --------
    >>> import numpy as np
    >>> quarter_turn_z = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    >>> np.round(quaternions_from_rotations(quarter_turn_z) ** 2, 6).tolist()
    [0.5, 0.0, 0.0, 0.5]
    """
    r = np.asarray(rotation, dtype=np.float64)
    lead = r.shape[:-2]
    outer = r.reshape(-1, 9) @ OUTER_MAP + OUTER_OFFSET  # (n, 16): 4 q q^T
    pivot = outer[:, ::5].argmax(axis=1)  # the diagonal's largest entry
    row = outer.reshape(-1, 4, 4)[np.arange(outer.shape[0]), pivot]  # 4 q_k q
    q = _canonical_sign(row / np.sqrt((row * row).sum(axis=1))[:, None])
    out: FloatArray = q.reshape(*lead, 4)
    return out


# --------------------------------------------------------------------------
# the boundary: validated single-frame and many-frame fits


def rotations_of_quaternions(quaternion: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices (N, 3, 3) of unit quaternions (N, 4) ``(w, x, y, z)``.

    The inverse of :func:`quaternions_from_rotations` (either sign of q).
    """
    q = np.asarray(quaternion, dtype=np.float64)
    entries = rotation_of(q[:, 0], q[:, 1], q[:, 2], q[:, 3])  # nine (N,) arrays
    out: FloatArray = np.stack(entries, axis=-1).reshape(len(q), 3, 3)
    return out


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

    rotation: FloatArray
    translation_mm: FloatArray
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

    def apply(self, points_mm: ArrayLike) -> FloatArray:
        """Transform points.

        Parameters
        ----------
        points_mm : array_like, shape (..., 3)

        Returns
        -------
        ndarray, shape (..., 3)
        """
        p = np.asarray(points_mm, dtype=np.float64)
        out: FloatArray = p @ self.rotation.T + self.translation_mm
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

    def as_quaternion(self) -> FloatArray:
        """The rotation as a unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

        The convention of :func:`quaternions_from_rotations`.

        Returns
        -------
        ndarray, shape (4,)
        """
        return quaternions_from_rotations(self.rotation)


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
        shapes, or collinear points (the rule of :data:`DEGENERATE_GAP_RTOL`).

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
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    if w is not None and (w.shape != (len(src),) or np.any(w < 0) or not np.all(np.isfinite(w))):
        raise KabschError("weights must be finite, non-negative and one per point")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise KabschError("source or target contains NaN/inf; drop those points first")
    used = len(src) if w is None else np.count_nonzero(w)
    if used < 3:
        raise KabschError(f"need at least 3 points with positive weight, got {used}")
    fits = solve_rigid(src[None], dst, weights=w)
    if not fits.ok[0]:
        raise KabschError(
            "points are collinear (to within the degeneracy rule): the rotation about "
            "their line is undetermined"
        )
    return RigidTransform(fits.rotation[0], fits.translation_mm[0], float(fits.rms_mm[0]))


def fit_rigid_frames(
    source_mm: ArrayLike, target_mm: ArrayLike, weights: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Fit one rigid transform per frame, all frames in one stacked solve.

    Parameters
    ----------
    source_mm : array_like, shape (n_frames, m, 3)
        Per-frame points (for example head markers in lab coordinates); NaN
        marks a point absent in that frame.
    target_mm : array_like, shape (m, 3) or (n_frames, m, 3)
        Reference positions, mm; NaN marks a point absent too.
    weights : array_like, shape (m,), optional
        Per-point weights, default ones.

    Returns
    -------
    rotations : ndarray, shape (n_frames, 3, 3)
    translations_mm : ndarray, shape (n_frames, 3)
    rms_mm : ndarray, shape (n_frames,)
        Weighted RMS residual per frame. Frames with fewer than 3 valid
        points, or degenerate ones (:data:`DEGENERATE_GAP_RTOL`), get NaN in
        all three outputs.

    Raises
    ------
    KabschError
        Bad shapes or weights.
    """
    src = np.asarray(source_mm, dtype=np.float64)
    if src.ndim != 3 or src.shape[2] != 3:
        raise KabschError(f"source must be (n_frames, m, 3); got {src.shape}")
    dst = np.asarray(target_mm, dtype=np.float64)
    if dst.shape not in ((src.shape[1], 3), src.shape):
        raise KabschError(f"target must be ({src.shape[1]}, 3) or {src.shape}; got {dst.shape}")
    w = None if weights is None else np.asarray(weights, dtype=np.float64)
    if w is not None and (w.shape != (src.shape[1],) or np.any(w < 0)):
        raise KabschError("weights must be non-negative and one per point")
    valid = np.asarray(np.isfinite(src).all(axis=2) & np.isfinite(dst).all(axis=-1), dtype=bool)
    fits = solve_rigid(src, dst, valid, w)
    ok = fits.ok[:, None]
    return (
        np.where(ok[..., None], fits.rotation, np.nan),
        np.where(ok, fits.translation_mm, np.nan),
        fits.rms_mm,
    )
