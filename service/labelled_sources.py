"""What the labelled-marker sources (QTM, NatNet) share.

QTM (:mod:`facestream.service.qtm_source`) and Motive's NatNet
(:mod:`facestream.service.natnet_source`) stream markers by label, not by
the layout's ids. Both feed runs of frames to a :class:`RunHandler` (the
server's ingest), match their labels to the model's layout with
:class:`LabelMapping` (the C3D loader's rule,
:func:`facestream.calibration.recording_labels.match_labels`; the v1 UDP
emulator uses it too), say a mid-session label change in the words of
:func:`describe_label_change`, and keep their counts in the server's one
record (:class:`SourceCounts`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol

import numpy as np
from facestream.calibration.layout import Layout
from facestream.calibration.recording_labels import match_labels
from facestream.protocol.errors import CorruptReason
from facestream.service.pipeline import MarkerRun
from facestream.service.status import ServerStats

__all__ = ["LabelMapping", "RunHandler", "SourceCounts", "describe_label_change"]


class RunHandler(Protocol):
    """What a labelled source feeds (:class:`facestream.service.ingest.Ingest`)."""

    def on_runs(self, source: str, runs: Sequence[MarkerRun], receive_ns: int) -> None: ...

    def on_source_state(self, source: str, state: str) -> None: ...


class LabelMapping:
    """Which stream columns hold which layout ids."""

    def __init__(
        self,
        labels: Sequence[str],
        layout: Layout,
        label_map: Mapping[str, str] | None,
        *,
        source: str,
    ) -> None:
        self.labels = tuple(labels)
        match = match_labels(self.labels, layout, label_map, source=source)
        self.match = match
        column = {lab: j for j, lab in enumerate(self.labels)}
        id_of = dict(zip(layout.names, layout.ids, strict=True))
        self.columns = np.array([column[lab] for _, lab in match.matched], dtype=np.intp)
        self.ids = tuple(id_of[name] for name, _ in match.matched)
        self._layout = layout

    def report(self, system: str, needed: Mapping[str, Sequence[int]]) -> str:
        """How many labels matched, and which needed markers the system lacks (capitals)."""
        id_to_name = dict(zip(self._layout.ids, self._layout.names, strict=True))
        have = set(self.ids)
        text = f"{len(self.labels)} {system} labels, {len(self.ids)} matched to the layout"
        for role, ids in needed.items():
            lacking = [f"{id_to_name.get(i, '?')} ({i})" for i in ids if i not in have]
            if lacking:
                text += f"; {system.upper()} LACKS {role} marker(s) {', '.join(lacking)}"
        if self.match.unmatched:
            text += f"; {len(self.match.unmatched)} label(s) not in the layout"
        return text


class SourceCounts:
    """A live source's counts, kept in the server's one :class:`ServerStats`.

    Mixed into :class:`facestream.service.qtm_source.QtmSource` and
    :class:`facestream.service.natnet_source.NatNetSource`, which set ``stats``
    and ``name``: their corrupt packets reach the status line's and the stop
    summary's ``corrupt`` (by source and reason), their datagrams from other
    hosts its ``rejected_senders``, the frames they hold back its
    ``frames_held_back``. Those two totals are the server's (other sources
    add to them); each source also keeps its own, which decide its messages.
    """

    stats: ServerStats
    name: str
    _foreign = 0  # this source's counts (ints: a class default is never shared state)
    _held_back = 0

    @property
    def corrupt(self) -> int:
        """Corrupt packets from this source so far (counted in the server's stats)."""
        return sum(self.stats.corrupt_by_source.get(self.name, {}).values())

    @property
    def foreign_datagrams(self) -> int:
        """Datagrams from other hosts this source did not read (in ``rejected_senders`` too)."""
        return self._foreign

    @property
    def frames_held_back(self) -> int:
        """Frames this source read but never sent on (labels unknown or changed)."""
        return self._held_back

    def count_foreign(self) -> int:
        """Count a datagram from another host, here and in the server's stats; this source's."""
        self.stats.rejected_senders += 1
        self._foreign += 1
        return self._foreign

    def count_held_back(self, n: int = 1) -> int:
        """Count ``n`` frames held back, here and in the server's stats; this source's so far."""
        self.stats.frames_held_back += n
        self._held_back += n
        return self._held_back

    def count_corrupt(self, reason: CorruptReason, detail: str) -> int:
        """Count a corrupt packet in the server's stats; return this source's count so far."""
        self.stats.count_corrupt(reason.value, detail, self.name)
        return self.corrupt


def describe_label_change(old: Sequence[str], new: Sequence[str]) -> str:
    """``'A' -> 'B'`` for renamed columns, then added and removed labels."""
    parts = [f"{a!r} -> {b!r}" for a, b in zip(old, new, strict=False) if a != b]
    if len(new) > len(old):
        parts.append(f"added {', '.join(map(repr, new[len(old) :]))}")
    elif len(old) > len(new):
        parts.append(f"removed {', '.join(map(repr, old[len(new) :]))}")
    return "; ".join(parts) or "same labels"
