"""Convert between numpy RGB arrays and wire :class:`proto.messages.Image` (jpeg / png / rgb8).

Compressed images are checked before they are decoded: :func:`image_header` reads the size, channel
count and bit depth from the file's own header (PNG ``IHDR``, JPEG ``SOF``) without decoding, and
:func:`decode_image` refuses an image whose header disagrees with the message, exceeds the limits or
is not 3-channel 8-bit, so a small file that would decode to a huge image is never allocated.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

from proto.errors import ProtoError
from proto.limits import DEFAULT_LIMITS, Limits
from proto.messages import IMAGE_ENCODINGS, Image

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_PNG_COLOUR_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}
"""PNG colour type -> channels (0 grey, 2 RGB, 3 palette, 4 grey + alpha, 6 RGBA)."""
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})
"""JPEG start-of-frame markers (C4 DHT, C8 JPG and CC DAC share the range but are not frames)."""
_JPEG_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})
"""JPEG markers without a length field (TEM, RST0-7)."""


class ImageHeader(NamedTuple):
    """What a compressed image's header says about the pixels it decodes to."""

    width: int
    height: int
    channels: int
    bit_depth: int
    """Bits per sample (PNG bit depth, JPEG sample precision)."""
    kind: str = ""
    """PNG colour type or JPEG frame type, for messages."""


def encode_image(rgb: np.ndarray, encoding: str = "rgb8", *, jpeg_quality: int = 90) -> Image:
    """Wrap an RGB image in an ``Image``.

    Args:
        rgb: uint8 (H, W, 3), channels R, G, B.
        encoding: ``"rgb8"`` (raw, no loss), ``"jpeg"`` (lossy) or ``"png"`` (lossless).
        jpeg_quality: 0-100, for ``"jpeg"`` only.
    """
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ProtoError("Image", "data", f"expected uint8 (H, W, 3) RGB, got {arr.dtype} {list(arr.shape)}")
    if encoding not in IMAGE_ENCODINGS:
        raise ProtoError("Image", "encoding", f"{encoding!r} is not one of {list(IMAGE_ENCODINGS)}")
    h, w = int(arr.shape[0]), int(arr.shape[1])
    if encoding == "rgb8":  # cv2 is imported lazily: most services never touch compressed images
        data = np.ascontiguousarray(arr).tobytes()
    else:
        import cv2  # deferred: only JPEG/PNG need OpenCV; most services never touch compressed images

        bgr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if encoding == "jpeg" else []
        ok, buf = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", bgr, params)
        if not ok:
            raise ProtoError("Image", "data", f"OpenCV could not encode {encoding}")
        data = buf.tobytes()
    return Image(encoding=encoding, width=w, height=h, data=data)


def _bad(encoding: str, why: str) -> ProtoError:
    return ProtoError("Image", "data", f"{encoding} data does not decode: {why}")


def _png_header(data: bytes) -> ImageHeader:
    if not data.startswith(_PNG_SIGNATURE):
        raise _bad("png", "missing PNG signature")
    if len(data) < 33 or data[12:16] != b"IHDR" or data[8:12] != b"\x00\x00\x00\x0d":
        raise _bad("png", "the first chunk is not a 13-byte IHDR")
    width, height, depth, colour = struct.unpack(">IIBB", data[16:26])
    if colour not in _PNG_COLOUR_CHANNELS:
        raise _bad("png", f"IHDR colour type {colour} is not a PNG colour type")
    if not data.endswith(_PNG_IEND):
        raise _bad("png", "truncated (does not end with the IEND chunk)")
    kind = {0: "grey", 2: "RGB", 3: "palette", 4: "grey+alpha", 6: "RGBA"}[colour]
    return ImageHeader(width, height, _PNG_COLOUR_CHANNELS[colour], depth, f"colour type {colour} ({kind})")


def _jpeg_header(data: bytes) -> ImageHeader:
    if not data.startswith(b"\xff\xd8"):
        raise _bad("jpeg", "missing SOI marker (FF D8)")
    n = len(data)
    i = 2
    while True:
        if i >= n or data[i] != 0xFF:
            raise _bad("jpeg", f"no marker at byte {i} before the SOF marker (truncated or corrupt)")
        while i < n and data[i] == 0xFF:  # fill bytes
            i += 1
        if i >= n:
            raise _bad("jpeg", "truncated before the SOF marker")
        marker = data[i]
        i += 1
        if marker in _JPEG_STANDALONE:
            continue
        if marker in (0xD8, 0xD9, 0xDA, 0x00):
            raise _bad("jpeg", f"marker FF {marker:02X} before any SOF marker")
        if i + 2 > n:
            raise _bad("jpeg", "truncated in a segment length")
        (length,) = struct.unpack(">H", data[i : i + 2])
        if length < 2 or i + length > n:
            raise _bad("jpeg", f"segment FF {marker:02X} of length {length} runs past the end")
        if marker in _JPEG_SOF:
            if length < 8:
                raise _bad("jpeg", f"SOF segment of length {length} is too short")
            precision, height, width, components = struct.unpack(">BHHB", data[i + 2 : i + 8])
            if not data.endswith(b"\xff\xd9"):
                raise _bad("jpeg", "truncated (does not end with the EOI marker FF D9)")
            return ImageHeader(width, height, components, precision, f"SOF{marker - 0xC0:X}")
        i += length


def image_header(data: bytes, encoding: str) -> ImageHeader:
    """Width, height, channels and bit depth of a ``png`` or ``jpeg`` file, read from its header only.

    PNG: the ``IHDR`` chunk (and the file must end with ``IEND``). JPEG: the segments are walked up to
    the first start-of-frame marker (and the file must end with ``EOI``). Nothing is decompressed.

    Raises:
        ProtoError: the header is missing, truncated or malformed (the reason says where).
    """
    if encoding == "png":
        return _png_header(data)
    if encoding == "jpeg":
        return _jpeg_header(data)
    raise ProtoError("Image", "encoding", f"{encoding!r} has no header (png and jpeg have)")


def check_image_header(image: Image, limits: Limits = DEFAULT_LIMITS) -> ImageHeader:
    """The header of a compressed ``image``, checked against the message and the limits.

    Raises ``ProtoError`` when the header's size differs from the message's width/height, exceeds
    ``limits.max_image_side``, or the image is not 3-channel 8-bit (grey, grey+alpha, RGBA and 16-bit
    images are refused; an 8-bit PNG palette decodes to RGB and is accepted).
    """
    head = image_header(image.data, image.encoding)
    enc = image.encoding
    if head.width == 0 or head.height == 0:
        raise _bad(enc, f"header says {head.width}x{head.height} pixels")
    if max(head.width, head.height) > limits.max_image_side:
        raise ProtoError(
            "Image",
            "data",
            f"{enc} header says {head.width}x{head.height}: over the limit of {limits.max_image_side} pixels",
        )
    if (head.width, head.height) != (image.width, image.height):
        raise ProtoError(
            "Image",
            "data",
            f"{enc} header says {head.width}x{head.height} != declared {image.width}x{image.height}",
        )
    if head.channels != 3 or head.bit_depth != 8:
        raise ProtoError(
            "Image",
            "data",
            f"{enc} is {head.channels}-channel {head.bit_depth}-bit ({head.kind}); expected 3-channel 8-bit",
        )
    return head


def decode_image(image: Image, limits: Limits = DEFAULT_LIMITS) -> np.ndarray:
    """The pixels of an ``Image`` as a writable uint8 (height, width, 3) RGB array.

    A compressed image's header is checked first (:func:`check_image_header`), so nothing is decoded
    (and no pixel buffer allocated) for a file whose header disagrees with the message or the limits.

    Raises ``ProtoError`` when compressed data does not decode or its size differs from width/height.
    """
    if image.encoding == "rgb8":
        return np.frombuffer(image.data, dtype=np.uint8).reshape(image.height, image.width, 3).copy()
    check_image_header(image, limits)
    import cv2  # deferred: only JPEG/PNG need OpenCV; most services never touch compressed images

    buf = np.frombuffer(image.data, dtype=np.uint8)
    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ProtoError("Image", "data", f"{image.encoding} data does not decode")
    if bgr.shape[:2] != (image.height, image.width):
        raise ProtoError(
            "Image",
            "data",
            f"decoded {bgr.shape[1]}x{bgr.shape[0]} != declared {image.width}x{image.height}",
        )
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
