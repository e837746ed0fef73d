"""Convert between numpy RGB arrays and wire :class:`proto.messages.Image` (jpeg / png / rgb8)."""

from __future__ import annotations

import numpy as np

from proto.errors import ProtoError
from proto.messages import IMAGE_ENCODINGS, Image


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
        import cv2

        bgr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR)
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if encoding == "jpeg" else []
        ok, buf = cv2.imencode(".jpg" if encoding == "jpeg" else ".png", bgr, params)
        if not ok:
            raise ProtoError("Image", "data", f"OpenCV could not encode {encoding}")
        data = buf.tobytes()
    return Image(encoding=encoding, width=w, height=h, data=data)


def decode_image(image: Image) -> np.ndarray:
    """The pixels of an ``Image`` as a writable uint8 (height, width, 3) RGB array.

    Raises ``ProtoError`` when compressed data does not decode or its size differs from width/height.
    """
    if image.encoding == "rgb8":
        return np.frombuffer(image.data, dtype=np.uint8).reshape(image.height, image.width, 3).copy()
    import cv2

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
