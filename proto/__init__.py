"""The wire contract: message types, msgpack codec, key expressions, validation.

Quick use::

    from proto import Frame, encode, decode, keys
    data = encode(frame)
    frame = decode(data, Frame)          # ProtoError on any bad input

The wire format for other languages is specified in ``proto/README.md``.
"""

from proto import keys
from proto.codec import SUPPORTED_VERSIONS, decode, encode
from proto.errors import ProtoError
from proto.image import decode_image, encode_image
from proto.limits import DEFAULT_LIMITS, Limits
from proto.messages import (
    Frame,
    Goal,
    HeightMap,
    HeightMapTile,
    Image,
    Intrinsics,
    Keypoints,
    MapInfo,
    Path,
    Pose,
    Prior,
    Status,
)
from proto.schema import SCHEMA_VERSION, Message, message_types

__all__ = [
    "DEFAULT_LIMITS",
    "SCHEMA_VERSION",
    "SUPPORTED_VERSIONS",
    "Frame",
    "Goal",
    "HeightMap",
    "HeightMapTile",
    "Image",
    "Intrinsics",
    "Keypoints",
    "Limits",
    "MapInfo",
    "Message",
    "Path",
    "Pose",
    "Prior",
    "ProtoError",
    "Status",
    "decode",
    "decode_image",
    "encode",
    "encode_image",
    "keys",
    "message_types",
]
