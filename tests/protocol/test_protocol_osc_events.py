"""OSC annotations: /face/in/event s in, /face/event s out (docs/protocol.md 3.7)."""

from __future__ import annotations

import pytest
from facestream.protocol.errors import CorruptReason, LocalProtocolError, RemoteProtocolError
from facestream.protocol.osc_input import decode_osc_event, is_osc_event
from facestream.protocol.osc_output import encode_osc_event
from hypothesis import given
from hypothesis import strategies as st
from protocol_spec_vectors import load_vectors
from pythonosc.osc_message import OscMessage
from pythonosc.osc_message_builder import OscMessageBuilder

OSCS = load_vectors("osc-vector")


def _python_osc(address: str, text: str) -> bytes:
    b = OscMessageBuilder(address)
    b.add_arg(text)
    return bytes(b.build().dgram)


def test_the_spec_vectors() -> None:
    vin, vout = OSCS["event-in"], OSCS["event-out"]
    assert decode_osc_event(bytes.fromhex(vin["datagram"])) == vin["text"]
    assert encode_osc_event(vout["text"]).hex() == vout["datagram"]
    assert _python_osc("/face/in/event", vin["text"]).hex() == vin["datagram"]


@given(st.text(alphabet=st.characters(blacklist_characters="\x00", blacklist_categories=("Cs",)),
               max_size=60))
def test_python_osc_reads_what_we_send_and_we_read_what_it_sends(text: str) -> None:
    out = encode_osc_event(text)
    msg = OscMessage(out)
    assert (msg.address, list(msg.params)) == ("/face/event", [text])
    dgram = _python_osc("/face/in/event", text)
    assert is_osc_event(dgram) and decode_osc_event(dgram) == text


@pytest.mark.parametrize(
    ("datagram", "reason", "match"),
    [
        (b"/face/in/markers\x00\x00\x00\x00,s\x00\x00x\x00\x00\x00", CorruptReason.TYPE,
         "not an OSC '/face/in/event' message"),
        (b"/face/in/event\x00\x00,f\x00\x00\x00\x00\x00\x00", CorruptReason.TYPE,
         "type tags ',f' are not ',s'"),
        (b"/face/in/event\x00\x00,s\x00\x00abcd", CorruptReason.FORMAT, "not terminated"),
        (b"/face/in/event\x00\x00,s\x00\x00ab\x00\x00junk", CorruptReason.LENGTH,
         "byte\\(s\\) after the padded string"),
        (b"/face/in/event\x00\x00,s\x00\x00\xff\xfe\x00\x00", CorruptReason.FORMAT, "not UTF-8"),
    ],
)
def test_bad_events_are_the_senders_fault(datagram: bytes, reason: CorruptReason,
                                          match: str) -> None:
    with pytest.raises(RemoteProtocolError, match=match) as info:
        decode_osc_event(datagram)
    assert info.value.reason is reason


def test_an_event_with_a_nul_cannot_be_sent() -> None:
    with pytest.raises(LocalProtocolError, match="cannot contain NUL"):
        encode_osc_event("a\x00b")
    assert not is_osc_event(b"/face/in/markers\x00\x00\x00\x00")
