"""Blendshape weights over OSC: the VMC protocol and facestream's ``/face/blend``.

``docs/protocol.md`` section 7 is normative. Two encoders, both of which own
every byte they emit (through :mod:`facestream.protocol.osc_wire`):

* :class:`VmcBlendEncoder` speaks the Virtual Motion Capture protocol
  ("VMC", the OSC dialect of VSeeFace, VMagicMirror, Warudo and VNyan) as a
  *performer*: per frame ``/VMC/Ext/OK``, ``/VMC/Ext/T``, one
  ``/VMC/Ext/Blend/Val (s name)(f value)`` per shape and last
  ``/VMC/Ext/Blend/Apply``; optionally, after ``T``, the head pose as
  ``/VMC/Ext/Bone/Pos (s "Head")(f p.x p.y p.z)(f q.x q.y q.z q.w)``.
  52 values are about 2.5 kB, more than one Ethernet datagram, so a frame
  is split into bundles of at most ``max_datagram_bytes`` and ``Apply``
  travels in the last one: a receiver
  applies a frame only after all its values arrived (UDP keeps no order
  across datagrams on the wire in general, but does on one loopback or LAN
  path, which is what VMC relies on).
* :class:`BlendOscEncoder` is the compact form for Pd/Max and experiment
  software: ``/face/blend`` with the S weights as floats, one message, and
  ``/face/blend/names`` with the S names as strings, which the sender repeats
  every few seconds so that a receiver started late learns them.

The message heads (address, type tags, the name strings) are built once at
construction; a frame only packs floats.

Axes. VMC bone poses are Unity's: metres, left-handed, +x right, +y up, +z
forward (the avatar's front). facestream's head coordinates are
right-handed with +x toward the subject's *left*, +y up, +z forward, in
mm. The change is a mirror of x: ``p_unity = 0.001 (-x, y, z)``, and a
rotation ``q = (w, x, y, z)`` becomes ``(x, -y, -z, w)`` in VMC's (x, y, z,
w) order (a mirror turns a rotation about axis ``a`` into one about ``(a_x,
-a_y, -a_z)`` by the same angle). VMC's bone position is the bone's local
position on the avatar, which a face tracker cannot know; the caller's
position (the service sends the head's movement since the first frame) is
sent as it is, and a receiver that applies bone positions should have that
off for this sender (docs/protocol.md section 7).

A frame the face is not tracked in (held,
:data:`~facestream.protocol.frame_flags.FLAG_HELD`, or head lost,
:data:`~facestream.protocol.frame_flags.FLAG_HEAD_LOST`) repeats the last
good frame's weights, and VMC's ``/VMC/Ext/OK`` then reports tracking status
0 ("lost"), so an avatar app can show that the face is not being tracked; a
measured or filled frame reports 1. The caller says which (``tracking``).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import LocalProtocolError
from .osc_wire import (
    _BUNDLE_OVERHEAD,
    _BUNDLE_TAG,
    DEFAULT_MAX_DATAGRAM_BYTES,
    _pack_u32,
    _pack_u64,
    encode_osc_message,
    osc_string,
    unix_to_ntp,
)

__all__ = [
    "VMC_MARIONETTE_PORT",
    "VMC_PERFORMER_PORT",
    "BlendOscEncoder",
    "VmcBlendEncoder",
]

VMC_MARIONETTE_PORT = 39539
"""Where an avatar app (a VMC "Marionette") listens by default."""
VMC_PERFORMER_PORT = 39540
"""Where a VMC "Performer" (a tracker) listens by default."""

_VAL_HEAD = osc_string("/VMC/Ext/Blend/Val") + osc_string(",sf")
_APPLY = encode_osc_message("/VMC/Ext/Blend/Apply")
# /VMC/Ext/OK (i loaded)(i calibration state)(i calibration mode)(i tracking status):
# loaded 1, calibrated (3), normal mode (0); tracking 1 ok, 0 lost.
_OK = {status: encode_osc_message("/VMC/Ext/OK", 1, 3, 0, status) for status in (0, 1)}
_T_HEAD = osc_string("/VMC/Ext/T") + osc_string(",f")
_F32 = struct.Struct(">f")
_BONE_HEAD = osc_string("/VMC/Ext/Bone/Pos") + osc_string(",sfffffff") + osc_string("Head")
# Head coordinates (mm, right-handed, +x subject's left) -> Unity (m, left-handed, +x right):
# position (x, y, z) -> 0.001 (-x, y, z); quaternion (w, x, y, z) -> (x, -y, -z, w).
_POSE_TO_UNITY = np.array(
    [
        [-1e-3, 0, 0, 0, 0, 0, 0],
        [0, 1e-3, 0, 0, 0, 0, 0],
        [0, 0, 1e-3, 0, 0, 0, 0],
        [0, 0, 0, 0, 1.0, 0, 0],
        [0, 0, 0, 0, 0, -1.0, 0],
        [0, 0, 0, 0, 0, 0, -1.0],
        [0, 0, 0, 1.0, 0, 0, 0],
    ]
).T  # row vector (N, 7) @ this -> (N, 7) Unity order


def _check_names(names: Sequence[str]) -> tuple[str, ...]:
    out = tuple(names)
    if not out or len(set(out)) != len(out):
        raise LocalProtocolError("blendshape names must be non-empty and distinct")
    for n in out:
        if not n or not n.isascii() or not n.isprintable():
            raise LocalProtocolError(f"blendshape name {n!r} is not printable ASCII")
    return out


def _weights(values: ArrayLike, n_frames: int, n_shapes: int) -> NDArray[np.float32]:
    w = np.asarray(values, dtype=np.float64)
    if w.shape != (n_frames, n_shapes):
        raise LocalProtocolError(f"weights must have shape ({n_frames}, {n_shapes}), got {w.shape}")
    if not np.all(np.isfinite(w)):
        raise LocalProtocolError("weights contain NaN or infinity")
    return w.astype(">f4")


class VmcBlendEncoder:
    """A frame of blendshape weights as VMC bundles.

    Parameters
    ----------
    names : sequence of str, length S
        Shape names, sent as they are (VMC matches them case-sensitively).
    max_datagram_bytes : int
        Largest bundle emitted (default 1472: one 1500-byte Ethernet frame).

    Examples
    --------
    >>> enc = VmcBlendEncoder(["jawOpen", "eyeBlinkLeft"])
    >>> [len(d) for d in enc.encode_batch([[0.5, 0.0]], times_s=[1.0], timetags_s=[0.0])[0]]
    [200]
    """

    def __init__(
        self, names: Sequence[str], *, max_datagram_bytes: int = DEFAULT_MAX_DATAGRAM_BYTES
    ) -> None:
        self.names = _check_names(names)
        self._heads = [_VAL_HEAD + osc_string(n) for n in self.names]
        self.max_datagram_bytes = int(max_datagram_bytes)
        # The largest element: OK, T, the head bone, the longest value, Apply.
        largest = max(len(_OK[1]), len(_BONE_HEAD) + 28, max(len(h) for h in self._heads) + 4)
        if self.max_datagram_bytes < _BUNDLE_OVERHEAD + 4 + largest + 4 + len(_APPLY):
            raise LocalProtocolError(f"max_datagram_bytes {max_datagram_bytes} is too small")

    def encode_batch(
        self,
        weights: ArrayLike,
        *,
        times_s: ArrayLike,
        timetags_s: ArrayLike,
        tracking: ArrayLike | None = None,
        head_poses: ArrayLike | None = None,
        head_valid: ArrayLike | None = None,
    ) -> list[list[bytes]]:
        """The bundles of each frame, in order; ``Apply`` ends each frame's last bundle.

        Parameters
        ----------
        weights : array_like, shape (N, S)
            Finite weights (sent as float32).
        times_s : array_like, shape (N,)
            ``/VMC/Ext/T``: seconds since the stream started.
        timetags_s : array_like, shape (N,)
            Capture times, unix s, for the bundle timetags.
        tracking : array_like of bool, shape (N,), optional
            False for a frame the face is not tracked in (held, head lost):
            ``/VMC/Ext/OK`` tracking status 0; default all True.
        head_poses : array_like, shape (N, 7), optional
            The head bone's pose in head coordinates: position mm, then
            quaternion (w, x, y, z); sent as ``/VMC/Ext/Bone/Pos Head`` in
            Unity's axes (module docstring). Default: no bone message.
        head_valid : array_like of bool, shape (N,), optional
            Frames whose ``head_poses`` row is sent (default all); a frame
            without a pose sends no bone message, so the avatar holds its head.
        """
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        n = len(t)
        w = _weights(weights, n, len(self.names))
        tags = np.asarray(timetags_s, dtype=np.float64).reshape(-1)
        ok = np.ones(n, dtype=bool) if tracking is None else np.asarray(tracking, dtype=bool)
        if tags.shape != (n,) or ok.shape != (n,) or not np.all(np.isfinite(t)):
            raise LocalProtocolError("times_s, timetags_s and tracking need one entry a frame")
        bones = self._head_bones(head_poses, head_valid, n)
        out: list[list[bytes]] = []
        for i in range(n):
            raw = w[i].tobytes()
            msgs = [_OK[int(ok[i])], _T_HEAD + _F32.pack(float(t[i]))]
            if bones[i]:
                msgs.append(bones[i])
            msgs += [h + raw[4 * j : 4 * j + 4] for j, h in enumerate(self._heads)]
            msgs.append(_APPLY)
            out.append(self._bundles(unix_to_ntp(float(tags[i])), msgs))
        return out

    @staticmethod
    def _head_bones(poses: ArrayLike | None, valid: ArrayLike | None, n: int) -> list[bytes]:
        """Each frame's ``/VMC/Ext/Bone/Pos Head`` message, or b"" for none."""
        if poses is None:
            return [b""] * n
        p = np.asarray(poses, dtype=np.float64)
        keep = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        if p.shape != (n, 7) or keep.shape != (n,):
            raise LocalProtocolError(
                f"head_poses must have shape ({n}, 7) and head_valid ({n},), got "
                f"{p.shape} and {keep.shape}"
            )
        if not np.all(np.isfinite(p[keep])):
            raise LocalProtocolError("head_poses contain NaN or infinity")
        unity = (p @ _POSE_TO_UNITY).astype(">f4")
        return [_BONE_HEAD + unity[i].tobytes() if keep[i] else b"" for i in range(n)]

    def _bundles(self, timetag: int, msgs: list[bytes]) -> list[bytes]:
        head = _BUNDLE_TAG + _pack_u64(timetag)
        bundles: list[bytes] = []
        parts: list[bytes] = [head]
        size = len(head)
        for m in msgs:
            if size + 4 + len(m) > self.max_datagram_bytes:
                bundles.append(b"".join(parts))
                parts, size = [head], len(head)
            parts += (_pack_u32(len(m)), m)
            size += 4 + len(m)
        bundles.append(b"".join(parts))
        return bundles


class BlendOscEncoder:
    """``/face/blend`` (S floats) and ``/face/blend/names`` (S strings).

    Parameters
    ----------
    names : sequence of str, length S
    prefix : str
        Address prefix, default ``"/face"``.
    bundle : bool
        Wrap each frame's message in a bundle timed at the capture time.
    """

    def __init__(self, names: Sequence[str], *, prefix: str = "/face", bundle: bool = True) -> None:
        self.names = _check_names(names)
        self.bundle = bundle
        s = len(self.names)
        self._head = osc_string(f"{prefix}/blend") + osc_string("," + "f" * s)
        self.names_message = encode_osc_message(f"{prefix}/blend/names", *self.names)
        """The ``/face/blend/names`` message: send it once and every few seconds."""

    def encode_batch(self, weights: ArrayLike, *, timetags_s: ArrayLike) -> list[bytes]:
        """One datagram per frame.

        Parameters
        ----------
        weights : array_like, shape (N, S)
        timetags_s : array_like, shape (N,)
            Capture times, unix s (ignored without bundles).
        """
        tags = np.asarray(timetags_s, dtype=np.float64).reshape(-1)
        w = _weights(weights, len(tags), len(self.names))
        out: list[bytes] = []
        for i in range(len(tags)):
            msg = self._head + w[i].tobytes()
            if self.bundle:
                tt = unix_to_ntp(float(tags[i])) if math.isfinite(tags[i]) else 1
                msg = _BUNDLE_TAG + _pack_u64(tt) + _pack_u32(len(msg)) + msg
            out.append(msg)
        return out
