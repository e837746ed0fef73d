"""Compressed images are checked from their header before OpenCV decodes (and allocates) them.

The decompression bomb of the issue: a ~760 KB PNG that decodes to 16000 x 16000 RGB (768 MB of
pixels; ``cv2.imdecode`` peaks at about 1.5 GB RSS on it) must be refused from its IHDR alone.
"""

from __future__ import annotations

import functools
import struct
import subprocess
import sys
import tracemalloc
import zlib

import numpy as np
import pytest

from proto import ProtoError
from proto.image import check_image_header, decode_image, encode_image, image_header
from proto.limits import DEFAULT_LIMITS
from proto.messages import Image
from tests.conftest import ROOT, child_env

BOMB_SIDE = 16000


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )


def _adler_combine(a1: int, a2: int, len2: int) -> int:
    """zlib's adler32_combine: the Adler-32 of A + B from those of A and B and B's length."""
    base = 65521
    rem = len2 % base
    s1 = a1 & 0xFFFF
    s2 = (rem * s1) % base
    s1 = (s1 + (a2 & 0xFFFF) + base - 1) % base
    s2 = (s2 + ((a1 >> 16) & 0xFFFF) + ((a2 >> 16) & 0xFFFF) + base - rem) % base
    return s1 | (s2 << 16)


def _adler_repeat(adler: int, length: int, n: int) -> int:
    """Adler-32 of ``n`` copies of a block of ``length`` bytes whose Adler-32 is ``adler``."""
    out = 1
    while n:
        if n & 1:
            out = _adler_combine(out, adler, length)
        adler = _adler_combine(adler, adler, length)
        length *= 2
        n >>= 1
    return out


@functools.lru_cache(maxsize=4)
def constant_png(side: int, value: int = 0x80, rows_per_block: int = 200) -> bytes:
    """A valid 8-bit RGB PNG of ``side`` x ``side`` pixels, all ``value``, made without holding its pixels.

    One block of rows is deflated once and repeated (a full flush makes each copy independent), the
    Adler-32 of the whole stream is combined from the block's: 16000 x 16000 takes a few tens of ms
    and about 760 KB, and ``cv2.imdecode`` really decodes it to 16000 x 16000.
    """
    n, rest = divmod(side, rows_per_block)
    if rest:
        raise ValueError(f"side {side} must be a multiple of {rows_per_block}")
    block = (b"\x00" + bytes([value]) * (side * 3)) * rows_per_block  # filter byte 0 + RGB per row
    comp = zlib.compressobj(9, zlib.DEFLATED, -15)
    raw = comp.compress(block) + comp.flush(zlib.Z_FULL_FLUSH)
    adler = _adler_repeat(zlib.adler32(block), len(block), n)
    idat = b"\x78\xda" + raw * n + b"\x03\x00" + struct.pack(">I", adler)  # 03 00: empty final block
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")


def bomb_image(declared: int = 224) -> Image:
    """The 16000 x 16000 PNG in a message that claims ``declared`` x ``declared`` pixels."""
    return Image(encoding="png", width=declared, height=declared, data=constant_png(BOMB_SIDE))


def smooth_rgb(h: int, w: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([(x * 255 // max(w - 1, 1)), (y * 255 // max(h - 1, 1)), (x + y) % 256], -1).astype(
        np.uint8
    )


def _png_of(arr: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", arr)
    assert ok
    return buf.tobytes()


def _jpeg_of(arr: np.ndarray, *params: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", arr, list(params))
    assert ok
    return buf.tobytes()


# ----------------------------------------------------------------------------------- the bomb
def test_the_forged_png_is_a_real_16000_square_png():
    data = constant_png(BOMB_SIDE)
    assert 500_000 < len(data) < 1_000_000
    assert image_header(data, "png")[:4] == (BOMB_SIDE, BOMB_SIDE, 3, 8)
    # the IDAT inflates to exactly 16000 rows of (filter byte + 48000 bytes), checked in pieces
    idat = data[33 + 8 : -12 - 4]
    inflate = zlib.decompressobj()
    total = 0
    for i in range(0, len(idat), 1 << 16):
        total += len(inflate.decompress(idat[i : i + (1 << 16)], 1 << 22))
        while inflate.unconsumed_tail:
            total += len(inflate.decompress(inflate.unconsumed_tail, 1 << 22))
    total += len(inflate.flush())
    assert inflate.eof and total == BOMB_SIDE * (BOMB_SIDE * 3 + 1)
    small = constant_png(400, value=77)  # the same recipe, small enough to decode here
    assert np.all(decode_image(Image(encoding="png", width=400, height=400, data=small)) == 77)


@pytest.mark.parametrize("declared", [224, BOMB_SIDE])
def test_the_png_bomb_is_refused_from_its_header(declared):
    image = bomb_image(declared)
    tracemalloc.start()
    try:
        with pytest.raises(ProtoError) as info:
            decode_image(image)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    reason = str(info.value)
    assert "16000x16000" in reason and f"limit of {DEFAULT_LIMITS.max_image_side}" in reason, reason
    assert peak < 4 * 1024 * 1024, peak  # nothing near the 768 MB of pixels


BOMB_SCRIPT = """
import resource, sys
from proto import ProtoError
from proto.image import decode_image
from tests.proto.test_image_headers import bomb_image
image = bomb_image()
import cv2  # loaded before the measurement
def hwm():
    return int(open("/proc/self/status").read().split("VmHWM:")[1].split()[0]) // 1024
before = hwm()
try:
    decode_image(image)
    print("decoded")
except ProtoError as e:
    print("refused", hwm() - before, e)
"""


def test_the_png_bomb_does_not_raise_the_peak_rss():
    """In a fresh process, so the peak RSS (VmHWM) is this call's alone; cv2 would reach ~1.5 GB."""
    out = subprocess.run(
        [sys.executable, "-c", BOMB_SCRIPT],
        cwd=ROOT,
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    verdict, grew_mb, reason = out.stdout.strip().split(" ", 2)
    assert verdict == "refused", out.stdout
    assert int(grew_mb) < 20, out.stdout
    assert "16000x16000" in reason


# ----------------------------------------------------------------------------------- PNG headers
def test_png_header_must_match_the_declared_size():
    data = _png_of(smooth_rgb(20, 30))
    assert image_header(data, "png")[:4] == (30, 20, 3, 8)
    with pytest.raises(ProtoError, match="header says 30x20 != declared 20x30"):
        decode_image(Image(encoding="png", width=20, height=30, data=data))


@pytest.mark.parametrize(
    "arr, what",
    [
        (np.zeros((8, 8), np.uint8), "1-channel 8-bit"),
        (np.zeros((8, 8, 4), np.uint8), "4-channel 8-bit"),
        (np.zeros((8, 8, 3), np.uint16), "3-channel 16-bit"),
    ],
    ids=["grey", "rgba", "16-bit"],
)
def test_png_that_is_not_rgb8_is_refused(arr, what):
    with pytest.raises(ProtoError, match=what):
        decode_image(Image(encoding="png", width=8, height=8, data=_png_of(arr)))


def test_truncated_or_forged_png_is_refused():
    data = _png_of(smooth_rgb(16, 16))
    for bad, why in [
        (data[: len(data) // 2], "IEND"),
        (data[:20], "IHDR"),
        (data[:8] + b"\x00\x00\x00\x0dIHDX" + data[16:], "IHDR"),
        (data[:25] + b"\x07" + data[26:], "colour type 7"),
    ]:
        with pytest.raises(ProtoError, match=why):
            decode_image(Image(encoding="png", width=16, height=16, data=bad))
    zero = data[:16] + struct.pack(">II", 0, 16) + data[24:]
    with pytest.raises(ProtoError, match="0x16"):
        decode_image(Image(encoding="png", width=16, height=16, data=zero))


# ----------------------------------------------------------------------------------- JPEG headers
def test_jpeg_header_is_read_from_the_sof_marker():
    import cv2

    rgb = smooth_rgb(48, 64)
    for params in ([], [cv2.IMWRITE_JPEG_PROGRESSIVE, 1], [cv2.IMWRITE_JPEG_OPTIMIZE, 1]):
        data = _jpeg_of(rgb, *params)
        assert image_header(data, "jpeg")[:4] == (64, 48, 3, 8)
        out = decode_image(Image(encoding="jpeg", width=64, height=48, data=data))
        assert out.shape == (48, 64, 3)
    with pytest.raises(ProtoError, match="header says 64x48 != declared 48x64"):
        decode_image(Image(encoding="jpeg", width=48, height=64, data=_jpeg_of(rgb)))


def test_jpeg_with_a_huge_sof_is_refused_before_decoding():
    data = _jpeg_of(smooth_rgb(16, 16))
    i = data.index(b"\xff\xc0")
    forged = data[: i + 5] + struct.pack(">HH", 30000, 30000) + data[i + 9 :]
    with pytest.raises(ProtoError, match="30000x30000: over the limit"):
        decode_image(Image(encoding="jpeg", width=16, height=16, data=forged))


def test_grey_jpeg_is_refused():
    with pytest.raises(ProtoError, match="1-channel 8-bit"):
        decode_image(Image(encoding="jpeg", width=16, height=16, data=_jpeg_of(np.zeros((16, 16), np.uint8))))


def test_truncated_jpeg_is_refused():
    data = _jpeg_of(smooth_rgb(32, 32))
    for cut in (3, 10, len(data) // 3, len(data) - 1):
        with pytest.raises(ProtoError, match="does not decode"):
            decode_image(Image(encoding="jpeg", width=32, height=32, data=data[:cut]))


def test_random_bytes_after_the_jpeg_magic_are_refused():
    rng = np.random.default_rng(7)
    for n in (0, 1, 2, 5, 50, 5000):
        for _ in range(20):
            data = b"\xff\xd8\xff" + rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            with pytest.raises(ProtoError):
                decode_image(Image(encoding="jpeg", width=32, height=32, data=data))


def test_random_bytes_after_the_png_signature_are_refused():
    rng = np.random.default_rng(8)
    for n in (0, 5, 25, 5000):
        for _ in range(20):
            data = b"\x89PNG\r\n\x1a\n" + rng.integers(0, 256, n, dtype=np.uint8).tobytes()
            with pytest.raises(ProtoError):
                decode_image(Image(encoding="png", width=32, height=32, data=data))


# ----------------------------------------------------------------------------------- valid images
@pytest.mark.parametrize("h, w", [(1, 1), (7, 13), (224, 224), (480, 640)])
def test_valid_images_of_the_stated_size_still_decode(h, w):
    rgb = smooth_rgb(h, w)
    for enc in ("png", "jpeg", "rgb8"):
        img = encode_image(rgb, enc)
        if enc != "rgb8":
            assert check_image_header(img)[:4] == (w, h, 3, 8)
        out = decode_image(img)
        assert out.shape == (h, w, 3) and out.dtype == np.uint8
        if enc != "jpeg":
            np.testing.assert_array_equal(out, rgb)


def test_the_limit_is_the_callers():
    from proto.limits import Limits

    img = encode_image(smooth_rgb(40, 40), "png")
    with pytest.raises(ProtoError, match="limit of 32"):
        decode_image(img, Limits(max_image_side=32))
    assert decode_image(img, Limits(max_image_side=40)).shape == (40, 40, 3)
