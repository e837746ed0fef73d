"""proto/README.md stays true: its generated tables and hex dump match the code."""

from __future__ import annotations

from proto import Frame, decode, encode, message_types
from proto.spec import README, example_frame, hex_dump, render


def test_readme_generated_blocks_are_current():
    text = README.read_text()
    assert render(text) == text, "proto/README.md is stale: run `python -m proto.spec --write`"
    for name in message_types():
        assert f"<!-- BEGIN table:{name} -->" in text


def test_hex_dump_is_of_a_decodable_frame_and_covers_every_byte():
    frame = example_frame()
    data = encode(frame)
    assert decode(data, Frame) == frame
    lines = hex_dump(data).splitlines()
    covered = sum(len(line[6:53].split()) for line in lines)
    assert covered == len(data)
    assert lines[0].startswith("0000  88")
