"""The server's stop reason: a public, read-only property that the summary reads."""

from __future__ import annotations

import pytest
from service_helpers import running_server


@pytest.mark.asyncio
async def test_the_first_stop_reason_is_the_servers_and_the_summarys(model):
    async with running_server(model) as srv:
        assert srv.server.stop_reason == ""
        srv.server.request_stop("operator asked")
        srv.server.request_stop("a later reason")  # the first one stands
        summary = await srv.wait_stopped()
    assert srv.server.stop_reason == summary.reason == "operator asked"
    assert "operator asked" in summary.text
    with pytest.raises(AttributeError, match="stop_reason"):
        srv.server.stop_reason = "rewritten"
