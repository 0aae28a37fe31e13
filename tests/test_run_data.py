"""The one decoder of a run (``recordings.run_data`` and the modules split from it)."""

from __future__ import annotations

from recordings.run_data import wire_size


def test_a_message_without_a_recorded_size_is_counted_as_the_sender_writes_it():
    """Issue 32, item 15: the count used :mod:`json`, the wire orjson, and the two differ for
    small floats. Route: the bytes the sender writes, counted by hand: orjson writes 3.369e-05
    as ``0.00003369``, so ``{"type":"measurement","x":[0.00003369]}`` is 39 bytes (json's
    ``3.369e-05`` made it 38)."""
    text = '{"type":"measurement","x":[0.00003369]}'
    assert len(text) == 39
    assert wire_size({"type": "measurement", "x": [3.369e-05]}) == 39


def test_a_message_of_ordinary_numbers_is_counted_byte_for_byte():
    """Route: the same message written out by hand in compact JSON (no spaces)."""
    msg = {"type": "plan", "seq": 12, "vt": 3.5, "ok": True, "n": None}
    assert wire_size(msg) == len('{"type":"plan","seq":12,"vt":3.5,"ok":true,"n":null}')
