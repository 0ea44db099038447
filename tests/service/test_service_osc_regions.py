"""--osc-regions: /face/regions carries the k region drivers' displacements (mm)."""

from __future__ import annotations

import numpy as np
import pytest
from facestream.service.commands.serve import register
from facestream.service.osc_output import ModelOscEncoder
from facestream.service.pipeline import FramePipeline
from service_helpers import build_model, disp_at, make_frame, osc_messages


@pytest.mark.parametrize("regions", [False, True])
def test_regions_message_only_when_asked(regions: bool) -> None:
    model = build_model(head=())
    pipeline = FramePipeline(model)
    encoder = ModelOscEncoder(model, regions=regions)
    ((datagram,),) = encoder.encode_batch(pipeline.process_frame(make_frame(model, 7)))
    assert len(datagram) <= 1472
    messages = osc_messages(datagram)
    assert ("/face/regions" in messages) is regions
    if regions:
        values = np.array(messages["/face/regions"], dtype=np.float64).reshape(-1, 3)
        np.testing.assert_allclose(values, disp_at(7, len(model.selected_ids)), atol=1e-4)


def test_serve_has_the_option() -> None:
    import argparse

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["serve", "--osc-regions"])
    assert args.osc_regions is True
