"""Fit a performer's own blendshape rig from a range-of-motion take.

Face-capture studios calibrate a performer by asking for posed expressions
(jaw open, smile left, brows up...), each held over a labelled time span,
between returns to neutral. With the take's marker displacements from rest
``D`` (T x 3n) and the known weights of each frame ``W`` (T x S: a pose's
shapes at their pose weights inside its span, 0 elsewhere, neutral
included), the rig's fields ``F`` (S x 3n) are the least-squares solution of
``W F = D``: each posed shape's field is, in effect, the mean displacement over
its span, with the neutral frames fixing the zero. Shapes no pose names get
zero fields (they come out 0, like gaze and tongue in the default rig).

:class:`RigFit` is the estimator; the ``facestream rig fit`` command (reading
C3D takes and a poses file) is :mod:`facestream.service.commands.rig`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from facestream.calibration.regions import NotFittedError
from facestream.calibration.rig import ARKIT_ANTAGONISTS, UNSEEN_NAMES, Rig
from numpy.typing import NDArray

__all__ = ["Pose", "RigFit"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Pose:
    """One posed expression of a range-of-motion take.

    Parameters
    ----------
    name : str
        The operator's label (``"smile left"``).
    start, stop : int
        Frames ``start <= t < stop`` of the take hold the pose.
    weights : mapping of str to float
        The shapes the pose activates and their weights, e.g.
        ``{"mouthSmileLeft": 1.0}``.
    """

    name: str
    start: int
    stop: int
    weights: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0 <= self.start < self.stop:
            raise ValueError(f"pose {self.name!r}: span {self.start}..{self.stop} is empty")
        if not self.weights or any(not 0 < w <= 1 for w in self.weights.values()):
            raise ValueError(f"pose {self.name!r}: weights must be in (0, 1] and not empty")


class RigFit:
    """Least-squares rig from posed spans of a take.

    Parameters
    ----------
    regularization_mm2 : float
        Ridge of the fitted rig's solve (see :class:`~facestream.calibration.rig.Rig`).
    antagonists : sequence of (str, str)
        Pairs the fitted rig's solve keeps apart; those whose two shapes are
        both among ``names`` are kept (default the ARKit pairs).

    Attributes
    ----------
    rig_ : Rig
        The fitted rig.
    pose_residual_rms_mm_ : dict of str to float
        Per pose, the RMS over its span's frames and markers of the take
        minus the fitted rig's displacement at the pose weights, mm.

    Examples
    --------
    >>> from facestream.calibration.rig_default import default_rig
    >>> truth = default_rig()
    >>> jaw = truth.names.index("jawOpen")
    >>> w = np.zeros((20, 52)); w[10:, jaw] = 1.0
    >>> fit = RigFit().fit(truth.displacements(w), [Pose("jaw", 10, 20, {"jawOpen": 1.0})],
    ...                    names=truth.names, rest_positions_mm=truth.rest_positions_mm,
    ...                    marker_names=truth.marker_names, layout_name="face57")
    >>> bool(np.allclose(fit.rig_.displacements_mm[jaw], truth.displacements_mm[jaw]))
    True
    """

    def __init__(
        self,
        *,
        regularization_mm2: float = 0.01,
        antagonists: Sequence[tuple[str, str]] = ARKIT_ANTAGONISTS,
    ) -> None:
        self.regularization_mm2 = regularization_mm2
        self.antagonists = antagonists

    def fit(
        self,
        disp_mm: FloatArray,
        poses: Sequence[Pose],
        *,
        names: Sequence[str],
        rest_positions_mm: FloatArray,
        marker_names: Sequence[str],
        layout_name: str,
        valid: NDArray[np.bool_] | None = None,
    ) -> RigFit:
        """Fit the fields of the posed shapes.

        Parameters
        ----------
        disp_mm : ndarray, shape (T, n, 3)
            The take's marker displacements from ``rest_positions_mm``, mm,
            head coordinates, layout order; finite where ``valid``.
        poses : sequence of Pose
            Non-overlapping spans within ``0..T``.
        names : sequence of str, length S
            The rig's shapes (e.g. ``ARKIT_NAMES``); every pose weight names one.
        rest_positions_mm : ndarray, shape (n, 3)
        marker_names : sequence of str, length n
        layout_name : str
        valid : ndarray of bool, shape (T,), optional
            Frames to fit (default all): False leaves a frame out of the fit
            and of the residuals (a frame with a marker gap too long to fill).

        Returns
        -------
        self
        """
        d = np.asarray(disp_mm, dtype=np.float64)
        n_frames, n = d.shape[0], len(marker_names)
        if d.ndim != 3 or d.shape[1:] != (n, 3):
            raise ValueError(f"disp_mm must have shape (T, {n}, 3), got {d.shape}")
        keep = np.ones(n_frames, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        if keep.shape != (n_frames,):
            raise ValueError(f"valid must have shape ({n_frames},), got {keep.shape}")
        if not np.all(np.isfinite(d[keep])):
            raise ValueError("disp_mm contains NaN or infinity in a frame to fit")
        names = tuple(names)
        weights = np.zeros((n_frames, len(names)))
        covered = np.zeros(n_frames, dtype=bool)
        if len({p.name for p in poses}) != len(poses):
            raise ValueError("pose names repeat: each pose needs its own name")
        for pose in poses:
            if pose.stop > n_frames:
                raise ValueError(f"pose {pose.name!r} ends at {pose.stop}, the take at {n_frames}")
            if covered[pose.start : pose.stop].any():
                raise ValueError(f"pose {pose.name!r} overlaps another pose")
            covered[pose.start : pose.stop] = True
            for shape, w in pose.weights.items():
                if shape not in names:
                    raise ValueError(f"pose {pose.name!r}: unknown shape {shape!r}")
                if shape in UNSEEN_NAMES:  # their weights are always 0 (docs/rig.md)
                    raise ValueError(
                        f"pose {pose.name!r}: {shape} is a gaze or tongue shape, which face "
                        "markers cannot see; a rig keeps its field at zero"
                    )
                weights[pose.start : pose.stop, names.index(shape)] = w
        for pose in poses:
            if not keep[pose.start : pose.stop].any():
                raise ValueError(f"pose {pose.name!r}: no frame of its span can be fitted")
        posed = np.flatnonzero(weights[keep].any(axis=0))
        flat = np.where(keep[:, None], d.reshape(n_frames, -1), 0.0)
        fields = np.zeros((len(names), 3 * n))
        sol, *_ = np.linalg.lstsq(weights[keep][:, posed], flat[keep], rcond=None)
        fields[posed] = sol
        self.rig_ = Rig(
            names=names,
            displacements_mm=fields.reshape(len(names), n, 3),
            rest_positions_mm=np.array(rest_positions_mm, dtype=np.float64),
            marker_names=tuple(marker_names),
            layout_name=layout_name,
            regularization_mm2=self.regularization_mm2,
            description={"source": "RigFit", "poses": [p.name for p in poses]},
            antagonists=tuple((a, b) for a, b in self.antagonists if a in names and b in names),
        )
        residual = flat - weights @ fields
        self.pose_residual_rms_mm_ = {
            p.name: float(np.sqrt(np.mean(residual[p.start : p.stop][keep[p.start : p.stop]] ** 2)))
            for p in poses
        }
        return self

    def __getattr__(self, name: str) -> object:
        if name.endswith("_") and not name.startswith("_"):
            raise NotFittedError(f"RigFit.{name} is not available before fit()")
        raise AttributeError(name)
