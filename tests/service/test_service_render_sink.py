"""``facestream serve --render``: the GL renderer sink writes real frames.

Needs a headless OpenGL context (EGL): the project-wide ``gl_session``
fixture skips these tests cleanly without one (the sink makes its own context). The
model's mesh comes from :func:`facestream.calibration.mesh.mesh_for_model` (the same
default face surface ``facestream calibrate --mesh default`` stores).
"""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest
from facestream.calibration.model_file import save_model
from facestream.protocol.marker_packet import encode_packet
from facestream.protocol.replay_log import LogHeader
from facestream.service.logfile import LogWriter
from service_helpers import build_model, make_frame, running_server

pytestmark = pytest.mark.gl


@pytest.fixture(scope="module")
def mesh_model():
    from facestream.calibration.mesh import mesh_for_model

    model = build_model()
    cols = [model.layout.index_of_id(i) for i in model.selected_ids]
    mesh = mesh_for_model(
        "default", model.layout, model.rest_positions_mm, cols, model.coefficients
    )
    return dataclasses.replace(model, mesh=mesh, model_id="")  # id recomputed with the mesh


def _write_log(path, model, count: int) -> None:
    header = LogHeader(layout_name=model.layout.name, rate_hz=120.0, source="test",
                       framing="udp", start_unix_ns=1_700_000_000_000_000_000)
    with LogWriter(path, header) as log:
        for i in range(count):
            log.append(i * 8333, encode_packet(make_frame(model, i)))


@pytest.mark.asyncio
@pytest.mark.parametrize("target", ["frames", "out.mp4"])
async def test_serve_renders_a_replay(gl_session, mesh_model, tmp_path, target):
    log = tmp_path / "s.log"
    _write_log(log, mesh_model, 24)
    out_path = tmp_path / target
    async with (
        asyncio.timeout(60),
        running_server(mesh_model, sources=[f"replay://{log}?speed=0.5"], receivers=0,
                       status_interval=0, render=str(out_path), render_size=64) as srv,
    ):
        summary = await srv.wait_stopped()
    server, out = srv.server, srv.out
    sink = server.renderer
    assert sink is not None and sink.available, out.getvalue()
    assert summary.frames_out == 24
    assert sink.errors == 0, out.getvalue()
    assert sink.rendered >= 1
    # Latest frame wins: every frame offered was either rendered or overwritten.
    assert sink.rendered + sink.dropped == 24
    assert f"render {out_path.name}" in summary.sinks
    if target == "frames":
        pngs = sorted(out_path.glob("frame_*.png"))
        assert len(pngs) == sink.rendered
        import imageio.v2 as imageio

        image = imageio.imread(pngs[-1])
        assert image.shape == (64, 64, 3)
        assert image.std() > 0  # a face, not a blank frame
    else:
        import imageio.v2 as imageio

        assert out_path.stat().st_size > 0
        reader = imageio.get_reader(out_path)
        try:
            assert reader.count_frames() == sink.rendered
            assert np.asarray(reader.get_data(0)).shape == (64, 64, 3)
        finally:
            reader.close()


def test_serve_cli_render_to_frames(gl_session, mesh_model, tmp_path):
    from facestream.service.cli import main

    model_path = tmp_path / "model.npz"
    save_model(model_path, mesh_model)
    log = tmp_path / "s.log"
    _write_log(log, mesh_model, 12)
    frames_dir = tmp_path / "frames"
    code = main(["serve", "--model", str(model_path), "--source", f"replay://{log}?speed=0",
                 "--render", str(frames_dir), "--render-size", "48", "--quiet"])
    assert code == 0
    assert len(list(frames_dir.glob("frame_*.png"))) >= 1
