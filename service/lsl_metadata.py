"""What the LSL streams of ``serve --lsl`` say about themselves: channels and meta-data.

What LabRecorder users and XDF readers (pyxdf, MoBILAB, EEGLAB's importer)
expect, after the XDF MoCap meta-data conventions:

* **``NAME``**, type ``MoCap``, at the stream's nominal rate, float32: for each
  marker in layout order three channels with ``label`` (``NAME_x``),
  ``marker`` (``NAME``), ``type`` ``PositionX|PositionY|PositionZ`` and
  ``unit`` ``millimeters``, then one ``frame_flags`` channel (type
  ``Flags``: measured / filled / held and the head-pose state, the bits of
  ``docs/protocol.md`` section 3.1; exact in float32). The description also
  holds ``model_id``, ``layout`` and ``setup/markers``: one ``marker`` per
  layout marker with its ``label``, ``id`` and whether the model selected it.
* **``NAME-frames``**, type ``FrameInfo``, irregular rate, float64 (exact
  for every integer below 2**53): ``frame_number``, ``device_time_us``,
  ``frame_flags``, the head pose (``head_x|y|z`` mm, ``head_qw|qx|qy|qz``,
  valid where the flags say so), the four features of
  ``docs/protocol.md`` section 3.3 (when the layout has their markers) and
  one ``unobserved_NAME`` channel (0 or 1) per selected marker: which
  markers of a filled or held frame were not measured. Each of its samples
  carries the time stamp of the MoCap sample of the same frame.

The functions here fill a ``pylsl.StreamInfo``'s description (``desc()``)
and import nothing of liblsl; :class:`facestream.service.lsl_output.LslSink`
makes the streams and pushes their samples.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from facestream.protocol.features import FEATURE_NAMES

__all__ = ["INFO_CHANNELS", "describe_frame_info", "describe_mocap", "frame_info_channels"]

INFO_CHANNELS = (
    "frame_number",
    "device_time_us",
    "frame_flags",
    "head_x",
    "head_y",
    "head_z",
    "head_qw",
    "head_qx",
    "head_qy",
    "head_qz",
)
"""The frame-info stream's first channels; the features and the per-marker flags follow."""

_AXIS_TYPES = {"x": "PositionX", "y": "PositionY", "z": "PositionZ"}
_FLAGS_UNIT = "bits (docs/protocol.md 3.1)"


def frame_info_channels(*, features: bool, selected_markers: Sequence[str]) -> tuple[str, ...]:
    """The frame-info stream's channel labels, in sample order.

    Parameters
    ----------
    features : bool
        Whether the four feature channels (``docs/protocol.md`` 3.3) follow
        the head pose.
    selected_markers : sequence of str
        The model's selected markers: one ``unobserved_NAME`` channel each, last.
    """
    return (
        INFO_CHANNELS
        + (FEATURE_NAMES if features else ())
        + tuple(f"unobserved_{m}" for m in selected_markers)
    )


def _marker_of(label: str) -> tuple[str, str]:
    """``("FH_R", "PositionX")`` for ``"FH_R_x"``; a label without an axis keeps its name."""
    name, _, axis = label.rpartition("_")
    kind = _AXIS_TYPES.get(axis.lower())
    return (name, kind) if name and kind else (label, "Position")


def describe_mocap(
    info: Any,
    labels: Sequence[str],
    *,
    model_id: str,
    layout_name: str,
    marker_ids: Sequence[int],
    selected_markers: Sequence[str],
) -> None:
    """Describe the MoCap stream: its channels, model, layout and markers.

    Parameters
    ----------
    info : pylsl.StreamInfo
        The stream's info, not yet given to an outlet.
    labels : sequence of str
        Position channel labels, ``NAME_x, NAME_y, NAME_z`` per marker,
        layout order; the ``frame_flags`` channel follows them.
    model_id, layout_name : str
        Named in the description.
    marker_ids : sequence of int
        Layout ids of the markers, layout order.
    selected_markers : sequence of str
        The model's selected markers, selection order.
    """
    desc = info.desc()
    channels = desc.append_child("channels")
    markers: list[str] = []
    for label in labels:
        marker, kind = _marker_of(label)
        if not markers or markers[-1] != marker:
            markers.append(marker)
        ch = channels.append_child("channel")
        ch.append_child_value("label", label)
        ch.append_child_value("marker", marker)
        ch.append_child_value("type", kind)
        ch.append_child_value("unit", "millimeters")
    ch = channels.append_child("channel")
    ch.append_child_value("label", "frame_flags")
    ch.append_child_value("type", "Flags")
    ch.append_child_value("unit", _FLAGS_UNIT)
    desc.append_child_value("model_id", model_id)
    desc.append_child_value("layout", layout_name)
    desc.append_child_value("coordinates", "head (x left, y up, z forward), millimeters")
    acq = desc.append_child("acquisition")
    acq.append_child_value("manufacturer", "facestream")
    acq.append_child_value("model", "facestream serve")
    setup = desc.append_child("setup")
    setup.append_child_value("name", layout_name)
    m_el = setup.append_child("markers")
    chosen = set(selected_markers)
    ids = list(marker_ids)
    for i, marker in enumerate(markers):
        el = m_el.append_child("marker")
        el.append_child_value("label", marker)
        if i < len(ids):
            el.append_child_value("id", str(ids[i]))
        el.append_child_value("selected", "true" if marker in chosen else "false")
    sel = desc.append_child("selected_markers")
    for marker in selected_markers:
        sel.append_child_value("marker", marker)


def describe_frame_info(
    info: Any, channels: Sequence[str], *, model_id: str, mocap_name: str
) -> None:
    """Describe the frame-info stream: its channels' labels and units, and its MoCap stream.

    Parameters
    ----------
    info : pylsl.StreamInfo
        The stream's info, not yet given to an outlet.
    channels : sequence of str
        Its channel labels (:func:`frame_info_channels`).
    model_id, mocap_name : str
        The model, and the name of the MoCap stream whose frames it describes.
    """
    desc = info.desc()
    desc.append_child_value("model_id", model_id)
    desc.append_child_value("mocap_stream", mocap_name)
    units = {
        "frame_number": "count",
        "device_time_us": "microseconds",
        "frame_flags": _FLAGS_UNIT,
    }
    el = desc.append_child("channels")
    for label in channels:
        ch = el.append_child("channel")
        ch.append_child_value("label", label)
        if label.startswith("head_q"):
            unit = "normalized"
        elif label.startswith("unobserved_"):
            unit = "boolean"
        else:
            unit = units.get(label, "millimeters")
        ch.append_child_value("unit", unit)
