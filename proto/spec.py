"""Generates the parts of ``proto/README.md`` that must match the code: field tables and the hex dump.

``python -m proto.spec`` prints them; ``python -m proto.spec --write`` rewrites the marked blocks of
``proto/README.md``. ``tests/proto/test_spec.py`` fails when the README is stale.
"""

from __future__ import annotations

import argparse
import re
import struct
import sys
from pathlib import Path

import numpy as np

from proto.codec import encode
from proto.messages import Frame, Image, Intrinsics
from proto.schema import Struct, field_docs, message_types

README = Path(__file__).with_name("README.md")


def example_frame() -> Frame:
    """The Frame shown byte by byte: a 2 x 2 rgb8 image, camera 10 m up looking down, no depth."""
    pixels = bytes([255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255])  # red, green / blue, white
    T = np.array(
        [[1.0, 0.0, 0.0, 5.0], [0.0, -1.0, 0.0, 2.0], [0.0, 0.0, -1.0, 10.0], [0.0, 0.0, 0.0, 1.0]]
    )  # camera z (forward) points down (-z world)
    return Frame(
        drone_id="d1",
        seq=7,
        stamp=1700000000.5,
        image=Image(encoding="rgb8", width=2, height=2, data=pixels),
        intrinsics=Intrinsics(fx=2.0, fy=2.0, cx=1.0, cy=1.0),
        world_T_camera=T,
    )


# ------------------------------------------------------------------------------------ hex dump
class _Dump:
    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0
        self.lines: list[str] = []

    def emit(self, start: int, end: int, depth: int, text: str) -> None:
        chunk = self.data[start:end]
        first = True
        for off in range(0, max(len(chunk), 1), 16):
            part = chunk[off : off + 16]
            hexs = " ".join(f"{b:02x}" for b in part)
            note = ("  " * depth + text) if first else ""
            self.lines.append(f"{start + off:04x}  {hexs:<47}  {note}".rstrip())
            first = False

    def take(self, n: int) -> bytes:
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def value(self, depth: int, label: str = "") -> object:
        start = self.pos
        b = self.take(1)[0]
        lab = f"{label}: " if label else ""
        if b <= 0x7F:
            self.emit(start, self.pos, depth, f"{lab}positive fixint {b}")
            return b
        if 0x80 <= b <= 0x8F or b in (0xDE, 0xDF):
            n = (
                b & 0x0F
                if b <= 0x8F
                else struct.unpack(">H" if b == 0xDE else ">I", self.take(2 if b == 0xDE else 4))[0]
            )
            self.emit(start, self.pos, depth, f"{lab}map, {n} entries")
            for _ in range(n):
                kstart = self.pos
                key = self._str_raw()
                self.emit(kstart, self.pos, depth + 1, f'key "{key}"')
                self.value(depth + 2, "")
            return None
        if 0x90 <= b <= 0x9F:
            n = b & 0x0F
            self.emit(start, self.pos, depth, f"{lab}array, {n} items")
            for _ in range(n):
                self.value(depth + 1)
            return None
        if 0xA0 <= b <= 0xBF or b in (0xD9, 0xDA, 0xDB):
            self.pos = start
            s = self._str_raw()
            self.emit(start, self.pos, depth, f'{lab}str "{s}"')
            return s
        if b in (0xC4, 0xC5, 0xC6):
            size = {0xC4: 1, 0xC5: 2, 0xC6: 4}[b]
            n = int.from_bytes(self.take(size), "big")
            self.emit(start, self.pos, depth, f"{lab}bin, {n} bytes follow")
            dstart = self.pos
            self.take(n)
            self.emit(dstart, self.pos, depth + 1, "(data)")
            return None
        if b == 0xCB:
            (f,) = struct.unpack(">d", self.take(8))
            self.emit(start, self.pos, depth, f"{lab}float64 {f!r}")
            return f
        if b in (0xCC, 0xCD, 0xCE, 0xCF):
            size = {0xCC: 1, 0xCD: 2, 0xCE: 4, 0xCF: 8}[b]
            n = int.from_bytes(self.take(size), "big")
            self.emit(start, self.pos, depth, f"{lab}uint{size * 8} {n}")
            return n
        if b == 0xC0:
            self.emit(start, self.pos, depth, f"{lab}nil")
            return None
        if b in (0xC2, 0xC3):
            self.emit(start, self.pos, depth, f"{lab}{'true' if b == 0xC3 else 'false'}")
            return b == 0xC3
        raise ValueError(f"hex dump: msgpack byte {b:#x} not handled")

    def _str_raw(self) -> str:
        b = self.take(1)[0]
        if 0xA0 <= b <= 0xBF:
            n = b & 0x1F
        else:
            n = int.from_bytes(self.take({0xD9: 1, 0xDA: 2, 0xDB: 4}[b]), "big")
        return self.take(n).decode()


def hex_dump(data: bytes) -> str:
    """Annotated hex dump of one msgpack message: offset, bytes, meaning."""
    d = _Dump(data)
    d.value(0)
    if d.pos != len(data):
        raise ValueError("trailing bytes")
    return "\n".join(d.lines)


def _annotate_arrays(frame: Frame) -> str:
    T = frame.world_T_camera
    return (
        f"`world_T_camera.data` holds the 16 float64 of {T.tolist()} row by row, little-endian "
        f"(`00 00 00 00 00 00 f0 3f` is 1.0, `00 00 00 00 00 00 14 40` is 5.0)."
    )


def table(cls: type[Struct]) -> str:
    docs = field_docs(cls)
    rows = ["| field | wire type | required | meaning |", "|---|---|---|---|"]
    for name, spec in cls.SCHEMA.items():
        doc = docs.get(name, "").replace("|", "\\|").replace("``", "`")
        req = "no" if spec.optional else "yes"
        rows.append(f"| `{name}` | {spec.wire_doc().replace(' (optional)', '')} | {req} | {doc} |")
    return "\n".join(rows)


def blocks() -> dict[str, str]:
    """Generated README blocks by marker name."""
    out: dict[str, str] = {}
    for name in ("Image", "Intrinsics"):
        out[f"table:{name}"] = table(Image if name == "Image" else Intrinsics)
    for name, cls in message_types().items():
        out[f"table:{name}"] = table(cls)
    frame = example_frame()
    data = encode(frame)
    out["hexdump"] = (
        f"{len(data)} bytes. Columns: offset (hex), bytes, meaning.\n\n```\n{hex_dump(data)}\n```\n\n"
        + _annotate_arrays(frame)
    )
    return out


_BLOCK_RE = re.compile(r"(<!-- BEGIN (?P<name>[\w:]+) -->\n)(?P<body>.*?)(<!-- END (?P=name) -->)", re.S)


def render(text: str) -> str:
    """``text`` with every marked block replaced by its generated content."""
    gen = blocks()

    def sub(m: re.Match[str]) -> str:
        name = m.group("name")
        if name not in gen:
            raise KeyError(f"README block {name!r} has no generator")
        return m.group(1) + gen[name].rstrip("\n") + "\n" + m.group(4)

    return _BLOCK_RE.sub(sub, text)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--write", action="store_true", help="rewrite the generated blocks of proto/README.md")
    args = p.parse_args(argv)
    if args.write:
        README.write_text(render(README.read_text()))
        return 0
    for name, body in blocks().items():
        sys.stdout.write(f"<!-- {name} -->\n{body}\n\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
