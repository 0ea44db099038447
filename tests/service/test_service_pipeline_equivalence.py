"""The plain path gives the general path's results, bit for bit, on random streams.

A :class:`FramePipeline` built with ``plain_path=False`` sends every run
through masking, head removal and the fill. The tests feed it and a default
pipeline the same seeded random sequence of runs: live frames and batches
(one past the buffers' capacity too), the selected markers in selection
order, shuffled, with ignored or head markers, with absent markers, with
more positions than ids, near rest and 1.5 m from it, corrupted by NaN,
±inf, 1e30, 1e154, 1e200 and values at the 10 m bound. Every field of every
batch must be the same bytes, and so must the wire flags, the counters, the
marker-set reports and the mesh. A last test checks the plain path was
taken at all, so that the comparison cannot pass by never using it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from facestream.calibration.model_file import RegionModelFile
from facestream.protocol.frame_flags import wire_flags
from facestream.service.pipeline import ArrayRun, FramePipeline
from facestream.service.results import ARRAY_FIELDS, BatchResult, MarkerSetReport
from service_helpers import build_model

# Every per-frame array of a result (the mesh is compared below), the one list
# the class itself uses, so that a field added later is compared too.
FIELDS = ARRAY_FIELDS
assert {"positions_mm", "disp_selected_mm", "unobserved", "head_pose"} <= set(FIELDS)
CORRUPT = (np.nan, np.inf, -np.inf, 1e30, -1e30, 1e154, 1e200, 9_999.0, -10_000.5, 1e-300)
SIZES = (1, 1, 1, 1, 2, 3, 8, 64, 65)  # 65: past the buffers' first capacity (64)
HEAD = (1, 2, 3, 12)


def _random_run(model: RegionModelFile, rng: np.random.Generator, first_frame: int) -> ArrayRun:
    """One run of a random marker set, size and corruption."""
    layout = model.layout
    selected = list(model.selected_ids)
    ignored = [i for i in layout.ids if i not in selected and i not in HEAD][:5]
    kind = rng.choice(["direct", "direct", "direct", "shuffled", "ignored", "absent", "head"])
    ids = list(selected)
    if kind == "shuffled":
        ids = [int(i) for i in rng.permutation(ids)]
    elif kind == "ignored":
        ids += [int(i) for i in rng.choice(ignored, size=2, replace=False)]
        ids = [int(i) for i in rng.permutation(ids)]
    elif kind == "absent":
        ids.remove(int(rng.choice(selected)))
    elif kind == "head":
        ids += list(HEAD)
    n = int(rng.choice(SIZES))
    rest = np.array([model.rest_positions_mm[layout.index_of_id(i)] for i in ids])
    pos = rest + rng.normal(0.0, 3.0, (n, len(ids), 3))
    if rng.random() < 0.15:  # far from rest, yet plausible: a face 1.5 m up in a lab
        pos += np.array([0.0, 1500.0, 0.0])
    if rng.random() < 0.3:  # a few corrupt coordinates
        for _ in range(int(rng.integers(1, 4))):
            pos[rng.integers(n), rng.integers(len(ids)), rng.integers(3)] = rng.choice(CORRUPT)
    if rng.random() < 0.1:  # more positions than ids: the extra rows are ignored
        pos = np.concatenate((pos, rng.normal(0.0, 1e3, (n, 2, 3))), axis=1)
    frames = np.arange(first_frame, first_frame + n, dtype=np.int64)
    return ArrayRun(tuple(ids), frames, frames * 8333, np.ascontiguousarray(pos))


def _assert_same(plain: BatchResult, general: BatchResult, where: str) -> None:
    count = general.count
    assert plain.count == count, where
    for name in FIELDS:
        a, b = getattr(plain, name)[:count], getattr(general, name)[:count]
        assert a.tobytes() == b.tobytes(), f"{where}: {name} differs: {a} != {b}"
    want = wire_flags(general.flags[:count], general.n_missing[:count]).tolist()
    assert plain.wire_flags().tolist() == want, where
    assert plain.wire_flag(count - 1) == want[-1], where
    if general.has_mesh:
        for i in {0, count - 1}:
            mesh_a, mesh_b = plain.mesh_vertices_mm(i), general.mesh_vertices_mm(i)
            assert mesh_a is not None and mesh_b is not None
            assert mesh_a.tobytes() == mesh_b.tobytes(), f"{where}: mesh of frame {i}"


def _compare(model: RegionModelFile, seed: int, n_runs: int, **options: object) -> int:
    """Feed both pipelines the same runs; return how many runs the plain one took plainly."""
    reports: dict[str, list[MarkerSetReport]] = {"plain": [], "general": []}
    pipes = {
        name: FramePipeline(
            model,
            plain_path=name == "plain",
            on_marker_set=reports[name].append,
            **options,  # type: ignore[arg-type]
        )
        for name in reports
    }
    plain_runs = 0
    general_runs = pipes["plain"]._process_general

    def counting(*args: object) -> None:
        nonlocal plain_runs
        plain_runs -= 1
        general_runs(*args)  # type: ignore[arg-type]

    pipes["plain"]._process_general = counting  # type: ignore[method-assign]
    rng = np.random.default_rng(seed)
    frame = 0
    for r in range(n_runs):
        run = _random_run(model, rng, frame)
        frame += len(run.frame_numbers)
        plain_runs += 1
        got = pipes["plain"].process_batch(run)
        want = pipes["general"].process_batch(run)
        where = f"seed {seed}, run {r} ({len(run.frame_numbers)} frames of {run.marker_ids})"
        if rng.random() < 0.7:  # sinks do not always ask: the cache must not depend on it
            _assert_same(got, want, where)
        assert pipes["plain"].has_good_frame == pipes["general"].has_good_frame, where
        a, b = pipes["plain"].stats, pipes["general"].stats
        assert (a.filled, a.held, a.head_frames) == (b.filled, b.held, b.head_frames), where
    assert reports["plain"] == reports["general"]
    return plain_runs


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize(
    "options",
    [
        {},
        {"min_observed_fraction": 0.75},
        {"max_abs_mm": 600.0},
    ],
    ids=["default", "holds-often", "bound-600mm"],
)
def test_the_plain_path_gives_the_general_paths_bytes(seed: int, options: dict) -> None:
    model = build_model(head=HEAD)
    assert _compare(model, seed, 150, **options) > 0


@pytest.mark.parametrize("min_observed_fraction", [0.5, 0.75])
def test_the_plain_path_gives_the_general_paths_bytes_far_from_the_origin(
    min_observed_fraction: float,
) -> None:
    # A model calibrated in lab coordinates, 4 m along x and y from the
    # origin: a live frame's Σ x² is beyond the coordinate test, so it is
    # tested on its displacements.
    model = build_model(head=HEAD)
    lab = dataclasses.replace(
        model, rest_positions_mm=model.rest_positions_mm + np.array([4000.0, 4000.0, 0.0])
    )
    runs = [_compare(lab, s, 300, min_observed_fraction=min_observed_fraction) for s in range(6)]
    assert sum(runs) > 600


@pytest.mark.parametrize("mesh_every_frame", [False, True])
def test_the_plain_path_gives_the_general_paths_mesh(mesh_every_frame: bool) -> None:
    model = build_model(head=HEAD, mesh_vertices=30)
    assert _compare(model, 7, 120, mesh_every_frame=mesh_every_frame) > 0


def test_a_third_of_the_random_runs_take_the_plain_path() -> None:
    # Without this, the comparisons above would pass with a plain path that
    # never runs: here a third of the runs are clean enough to take it.
    model = build_model(head=HEAD)
    plain_runs = sum(_compare(model, seed, 150) for seed in range(3))
    assert plain_runs > 3 * 150 // 3
