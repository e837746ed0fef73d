"""The one error type of the wire contract."""

from __future__ import annotations


class ProtoError(ValueError):
    """A message failed to encode, decode or validate.

    Attributes:
        msg_type: message type name (``"Frame"``, ...) or ``"?"`` when the type is not known yet.
        field: dotted field path (``"image.width"``) or ``""`` for the message as a whole.
        reason: human readable reason.
    """

    def __init__(self, msg_type: str, field: str, reason: str) -> None:
        self.msg_type = msg_type
        self.field = field
        self.reason = reason
        where = f"{msg_type}.{field}" if field else msg_type
        super().__init__(f"{where}: {reason}")

    def __reduce__(self):  # keep pickling (multiprocessing, logging) working
        return (type(self), (self.msg_type, self.field, self.reason))
