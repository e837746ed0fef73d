"""Field specs and the ``Struct`` / ``Message`` bases that every wire type is built from.

Each message dataclass declares a ``SCHEMA`` mapping field name -> ``Spec``. A spec knows how to

* ``coerce`` a Python value at construction time (``__post_init__``): dtype conversion, shape, range and
  finiteness checks, and
* ``from_wire`` / ``to_wire``: the strict msgpack-level representation (exact dtype strings, byte counts,
  limits checked before allocating).

Every failure surfaces as :class:`proto.errors.ProtoError` naming the message type, the dotted field
path and the reason. Construction validates, so a message object that exists is valid.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import re
import textwrap
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

from proto.errors import ProtoError
from proto.keys import ID_RE, validate_drone_id
from proto.limits import DEFAULT_LIMITS, Limits

SCHEMA_VERSION = 2
"""Value of ``"v"`` in every message this code writes; the only version it reads."""


class Bad(Exception):
    """Internal: a field failed; converted to ``ProtoError`` by the owning struct."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(field, reason)
        self.field = field
        self.reason = reason


def _join(outer: str, inner: str) -> str:
    if not inner:
        return outer
    if inner.startswith("["):
        return outer + inner
    return f"{outer}.{inner}"


def _is_int(v: Any) -> bool:
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)


class Spec:
    """How one field is validated and carried on the wire."""

    optional: bool = False

    def coerce(self, v: Any) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def from_wire(self, w: Any, limits: Limits) -> Any:
        return w

    def to_wire(self, v: Any) -> Any:
        return v

    def equal(self, a: Any, b: Any) -> bool:
        return bool(a == b)

    def wire_doc(self) -> str:  # used by the spec generator
        return type(self).__name__


class Str(Spec):
    def __init__(self, *, nonempty: bool = True, ident: bool = False, max_len: int = 256) -> None:
        self.nonempty = nonempty
        self.ident = ident
        self.max_len = max_len

    def coerce(self, v: Any) -> str:
        if not isinstance(v, str):
            raise Bad("", f"expected str, got {type(v).__name__}")
        if self.nonempty and not v:
            raise Bad("", "must not be empty")
        if len(v) > self.max_len:
            raise Bad("", f"longer than {self.max_len} characters")
        if self.ident and not ID_RE.fullmatch(v):
            raise Bad("", f"{v!r} is not a valid id (1-64 of A-Z a-z 0-9 _ . -, starting alphanumeric)")
        return v

    def from_wire(self, w: Any, limits: Limits) -> Any:
        if isinstance(w, str) and len(w) > limits.max_string_len:
            raise Bad("", f"string longer than limit {limits.max_string_len}")
        return w

    def wire_doc(self) -> str:
        return "id string" if self.ident else "string"


class DroneId(Str):
    """A drone id as :func:`proto.keys.validate_drone_id` accepts it."""

    def __init__(self) -> None:
        super().__init__(ident=True, max_len=64)

    def coerce(self, v: Any) -> str:
        try:
            return validate_drone_id(v)
        except ProtoError as e:
            raise Bad("", e.reason) from None

    def wire_doc(self) -> str:
        return "drone id string"


WKT_CRS_KEYWORDS = (
    "PROJCS", "GEOGCS", "GEOCCS", "VERT_CS", "COMPD_CS", "LOCAL_CS", "FITTED_CS",  # WKT1 (OGC 01-009)
    "PROJCRS", "PROJECTEDCRS", "GEOGCRS", "GEOGRAPHICCRS", "GEODCRS", "GEODETICCRS", "VERTCRS",
    "VERTICALCRS", "COMPOUNDCRS", "ENGCRS", "ENGINEERINGCRS", "BOUNDCRS", "DERIVEDPROJCRS",
)  # fmt: skip
"""The keywords a WKT CRS (WKT1, or WKT2 of ISO 19162) starts with."""

_AUTH_CODE_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,31}:[A-Za-z0-9_.-]{1,32}")
_WKT_HEAD_RE = re.compile(r"([A-Z_12]+)\s*[\[(]")


class Crs(Spec):
    """A coordinate reference system as text: ``AUTHORITY:CODE`` (``EPSG:32633``, ``OGC:CRS84``) or a
    WKT string (WKT1 or WKT2), at most ``max_len`` characters; ``""`` means none (coerced to None).

    Checked here without a projection library: the form of an authority code, or a WKT that starts
    with a CRS keyword, ends with its closing bracket and whose brackets and quotes balance; no control
    characters but whitespace. Whether the authority knows the code is for the receiver (pyproj)."""

    def __init__(self, max_len: int) -> None:
        self.max_len = max_len

    def coerce(self, v: Any) -> str | None:
        if not isinstance(v, str):
            raise Bad("", f"expected str, got {type(v).__name__}")
        if not v:
            return None
        if len(v) > self.max_len:
            raise Bad("", f"longer than {self.max_len} characters")
        if v != v.strip():
            raise Bad("", "leading or trailing whitespace")
        if any(ord(ch) < 32 and ch not in "\t\n\r" or ord(ch) == 127 for ch in v):
            raise Bad("", "control characters are not allowed")
        if _AUTH_CODE_RE.fullmatch(v):
            return v
        head = _WKT_HEAD_RE.match(v)
        if head is None or head.group(1) not in WKT_CRS_KEYWORDS:
            raise Bad("", f"{v[:40]!r} is neither AUTHORITY:CODE (e.g. EPSG:32633) nor a WKT CRS")
        _check_wkt_brackets(v)
        return v

    def from_wire(self, w: Any, limits: Limits) -> Any:
        if isinstance(w, str) and len(w) > self.max_len:
            raise Bad("", f"string longer than {self.max_len} characters")
        return w

    def wire_doc(self) -> str:
        return f'CRS string, "AUTH:CODE" or WKT, <= {self.max_len} characters'


def _check_wkt_brackets(v: str) -> None:
    """Brackets ``[ ]`` / ``( )`` balance outside double-quoted text (``""`` escapes a quote) and the
    first one closes at the end of the string."""
    depth = 0
    quoted = False
    for i, ch in enumerate(v):
        if ch == '"':
            quoted = not quoted  # "" inside a quoted text toggles twice: still quoted
        elif quoted:
            continue
        elif ch in "[(":
            depth += 1
        elif ch in "])":
            depth -= 1
            if depth == 0 and v[i + 1 :].strip():  # (so depth never goes below 0)
                raise Bad("", f"WKT: text after the closing bracket at character {i}")
    if quoted:
        raise Bad("", "WKT: unterminated quoted text")
    if depth:
        raise Bad("", "WKT: unbalanced brackets")


class Int(Spec):
    def __init__(self, lo: int | None = 0, hi: int | None = 2**63 - 1) -> None:
        self.lo = lo
        self.hi = hi

    def coerce(self, v: Any) -> int:
        if not _is_int(v):
            raise Bad("", f"expected int, got {type(v).__name__}")
        v = int(v)
        if self.lo is not None and v < self.lo:
            raise Bad("", f"{v} < {self.lo}")
        if self.hi is not None and v > self.hi:
            raise Bad("", f"{v} > {self.hi}")
        return v

    def wire_doc(self) -> str:
        lo = "" if self.lo is None else f" >= {self.lo}"
        return f"int{lo}"


class Float(Spec):
    def __init__(
        self,
        lo: float | None = None,
        hi: float | None = None,
        *,
        lo_open: bool = False,
        allow_inf: bool = False,
    ) -> None:
        self.lo = lo
        self.hi = hi
        self.lo_open = lo_open
        self.allow_inf = allow_inf

    def coerce(self, v: Any) -> float:
        if not _is_number(v):
            raise Bad("", f"expected a number, got {type(v).__name__}")
        f = float(v)
        if math.isnan(f):
            raise Bad("", "NaN not allowed")
        if math.isinf(f) and not self.allow_inf:
            raise Bad("", "inf not allowed")
        if self.lo is not None and (f < self.lo or (self.lo_open and f == self.lo)):
            raise Bad("", f"{f} {'<=' if self.lo_open else '<'} {self.lo}")
        if self.hi is not None and f > self.hi:
            raise Bad("", f"{f} > {self.hi}")
        return f

    def to_wire(self, v: Any) -> float:
        return float(v)

    def wire_doc(self) -> str:
        parts = []
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {self.lo:g}")
        if self.hi is not None:
            parts.append(f"<= {self.hi:g}")
        if self.allow_inf:
            parts.append("+inf allowed")
        return "float64" + (f" ({', '.join(parts)})" if parts else "")


class Enum(Spec):
    def __init__(self, *values: str) -> None:
        self.values = values

    def coerce(self, v: Any) -> str:
        if not isinstance(v, str) or v not in self.values:
            raise Bad("", f"{v!r} is not one of {list(self.values)}")
        return v

    def wire_doc(self) -> str:
        return "string, one of " + ", ".join(f'"{x}"' for x in self.values)


class Bytes(Spec):
    def coerce(self, v: Any) -> bytes:
        if isinstance(v, bytearray | memoryview):
            v = bytes(v)
        if not isinstance(v, bytes):
            raise Bad("", f"expected bytes, got {type(v).__name__}")
        return v

    def wire_doc(self) -> str:
        return "bin"


class Opt(Spec):
    optional = True

    def __init__(self, inner: Spec) -> None:
        self.inner = inner

    def coerce(self, v: Any) -> Any:
        return None if v is None else self.inner.coerce(v)

    def from_wire(self, w: Any, limits: Limits) -> Any:
        return None if w is None else self.inner.from_wire(w, limits)

    def to_wire(self, v: Any) -> Any:
        return None if v is None else self.inner.to_wire(v)

    def equal(self, a: Any, b: Any) -> bool:
        if a is None or b is None:
            return a is None and b is None
        return self.inner.equal(a, b)

    def wire_doc(self) -> str:
        return self.inner.wire_doc() + " (optional)"


class Dict(Spec):
    """``str -> number`` map (counters, metrics)."""

    def __init__(self, value: Spec) -> None:
        self.value = value

    def coerce(self, v: Any) -> dict[str, Any]:
        if not isinstance(v, Mapping):
            raise Bad("", f"expected a map, got {type(v).__name__}")
        out: dict[str, Any] = {}
        for k, x in v.items():
            if not isinstance(k, str) or not k or len(k) > 128:
                raise Bad("", f"bad key {k!r} (non-empty str up to 128 chars)")
            try:
                out[k] = self.value.coerce(x)
            except Bad as e:
                raise Bad(f"[{k!r}]", e.reason) from None
        return out

    def from_wire(self, w: Any, limits: Limits) -> Any:
        if isinstance(w, Mapping) and len(w) > limits.max_dict_entries:
            raise Bad("", f"more than {limits.max_dict_entries} entries")
        return w

    def to_wire(self, v: Any) -> dict[str, Any]:
        return {k: self.value.to_wire(x) for k, x in v.items()}

    def wire_doc(self) -> str:
        return f"map string -> {self.value.wire_doc()}"


_DTYPES: dict[str, np.dtype] = {
    "uint8": np.dtype("<u1"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
}


class Arr(Spec):
    """An n-d array: wire form ``{"dtype": str, "shape": [int...], "data": bin little-endian C order}``.

    ``shape`` entries are exact sizes or ``None`` (any size). ``nan`` / ``posinf`` allow those values;
    ``lo`` / ``hi`` bound the other values.
    """

    def __init__(
        self,
        dtype: str,
        shape: tuple[int | None, ...],
        *,
        nan: bool = False,
        posinf: bool = False,
        lo: float | None = None,
        hi: float | None = None,
    ) -> None:
        self.dtype_name = dtype
        self.dtype = _DTYPES[dtype]
        self.shape = shape
        self.nan = nan
        self.posinf = posinf
        self.lo = lo
        self.hi = hi

    def coerce(self, v: Any) -> np.ndarray:
        a = np.asarray(v)
        if a.dtype.kind not in "biuf":
            raise Bad("", f"expected a numeric array, got dtype {a.dtype}")
        if self.dtype.kind in "iu" and a.dtype.kind == "f":
            raise Bad("", f"expected {self.dtype_name}, got float array {a.dtype}")
        if a.dtype != self.dtype:
            a = a.astype(self.dtype)
        if a.ndim != len(self.shape):
            raise Bad(
                "", f"expected {len(self.shape)}-d array {self._shape_str()}, got shape {list(a.shape)}"
            )
        for n, want in zip(a.shape, self.shape):
            if want is not None and n != want:
                raise Bad("", f"expected shape {self._shape_str()}, got {list(a.shape)}")
        if self.dtype.kind == "f" and a.size:
            finite = np.isfinite(a)
            if not finite.all():
                if not self.nan and np.isnan(a).any():
                    raise Bad("", "NaN not allowed")
                if np.isneginf(a).any() or (not self.posinf and np.isposinf(a).any()):
                    raise Bad("", "inf not allowed")
            if self.lo is not None or self.hi is not None:
                vals = a[finite]
                if self.lo is not None and vals.size and vals.min() < self.lo:
                    raise Bad("", f"value {float(vals.min())} < {self.lo}")
                if self.hi is not None and vals.size and vals.max() > self.hi:
                    raise Bad("", f"value {float(vals.max())} > {self.hi}")
        elif a.size and (self.lo is not None or self.hi is not None):
            if self.lo is not None and a.min() < self.lo:
                raise Bad("", f"value {int(a.min())} < {self.lo}")
            if self.hi is not None and a.max() > self.hi:
                raise Bad("", f"value {int(a.max())} > {self.hi}")
        return a

    def _shape_str(self) -> str:
        return "(" + ", ".join("*" if s is None else str(s) for s in self.shape) + ")"

    def from_wire(self, w: Any, limits: Limits) -> np.ndarray:
        if not isinstance(w, Mapping):
            raise Bad("", f"expected an array map {{dtype, shape, data}}, got {type(w).__name__}")
        if set(w.keys()) != {"dtype", "shape", "data"}:
            raise Bad("", f"array map must have exactly dtype, shape, data; got {sorted(map(str, w))}")
        dtype, shape, data = w["dtype"], w["shape"], w["data"]
        if dtype != self.dtype_name:
            raise Bad("dtype", f"expected {self.dtype_name!r}, got {dtype!r}")
        if not isinstance(shape, list | tuple) or not all(_is_int(s) and s >= 0 for s in shape):
            raise Bad("shape", f"expected a list of non-negative ints, got {shape!r}")
        if len(shape) != len(self.shape):
            raise Bad("shape", f"expected {len(self.shape)} dims {self._shape_str()}, got {list(shape)}")
        count = 1
        for s in shape:
            count *= int(s)
        if count > limits.max_array_elements:
            raise Bad("shape", f"{count} elements exceed the limit {limits.max_array_elements}")
        if not isinstance(data, bytes):
            raise Bad("data", f"expected bin, got {type(data).__name__}")
        if len(data) != count * self.dtype.itemsize:
            raise Bad(
                "data", f"{len(data)} bytes, expected {count * self.dtype.itemsize} for shape {list(shape)}"
            )
        return np.frombuffer(data, dtype=self.dtype).reshape([int(s) for s in shape]).copy()

    def to_wire(self, v: np.ndarray) -> dict[str, Any]:
        a = np.ascontiguousarray(v, dtype=self.dtype)
        return {"dtype": self.dtype_name, "shape": list(a.shape), "data": a.tobytes()}

    def equal(self, a: Any, b: Any) -> bool:
        if a.shape != b.shape:
            return False
        return bool(np.array_equal(a, b, equal_nan=self.dtype.kind == "f"))

    def wire_doc(self) -> str:
        extra = []
        if self.nan:
            extra.append("NaN allowed")
        if self.posinf:
            extra.append("+inf allowed")
        if not extra and self.dtype.kind == "f":
            extra.append("finite")
        if self.lo is not None:
            extra.append(f">= {self.lo}")
        if self.hi is not None:
            extra.append(f"<= {self.hi}")
        return f"array {self.dtype_name} {self._shape_str()}" + (f", {', '.join(extra)}" if extra else "")


class Nested(Spec):
    def __init__(self, cls: type[Struct]) -> None:
        self.cls = cls

    def coerce(self, v: Any) -> Struct:
        if not isinstance(v, self.cls):
            raise Bad("", f"expected {self.cls.__name__}, got {type(v).__name__}")
        return v

    def from_wire(self, w: Any, limits: Limits) -> Struct:
        try:
            return self.cls._from_wire(w, limits)
        except ProtoError as e:
            raise Bad(e.field, e.reason) from None

    def to_wire(self, v: Struct) -> dict[str, Any]:
        return v._to_wire_fields()

    def equal(self, a: Any, b: Any) -> bool:
        return bool(a == b)

    def wire_doc(self) -> str:
        return f"map {self.cls.__name__}"


class Struct:
    """Base of wire structs (nested maps without ``v`` / ``type``)."""

    SCHEMA: ClassVar[dict[str, Spec]] = {}

    def __post_init__(self) -> None:
        name = type(self).__name__
        for fname, spec in self.SCHEMA.items():
            try:
                value = spec.coerce(getattr(self, fname))
            except Bad as e:
                raise ProtoError(name, _join(fname, e.field), e.reason) from None
            object.__setattr__(self, fname, value)
        try:
            self._check()
        except Bad as e:
            raise ProtoError(name, e.field, e.reason) from None

    def _check(self) -> None:
        """Cross-field rules; raise ``Bad(field, reason)``."""

    def _to_wire_fields(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for fname, spec in self.SCHEMA.items():
            value = getattr(self, fname)
            if value is None and spec.optional:
                continue
            out[fname] = spec.to_wire(value)
        return out

    @classmethod
    def _from_wire(cls, w: Any, limits: Limits, skip: tuple[str, ...] = ()) -> Any:
        name = cls.__name__
        if not isinstance(w, Mapping):
            raise ProtoError(name, "", f"expected a map, got {type(w).__name__}")
        for key in w:
            if not isinstance(key, str):
                raise ProtoError(name, "", f"map key {key!r} is not a string")
            if key not in cls.SCHEMA and key not in skip:
                raise ProtoError(name, key, "unknown field")
        values: dict[str, Any] = {}
        for fname, spec in cls.SCHEMA.items():
            if fname not in w:
                if spec.optional:
                    values[fname] = None
                    continue
                raise ProtoError(name, fname, "missing field")
            try:
                values[fname] = spec.from_wire(w[fname], limits)
            except Bad as e:
                raise ProtoError(name, _join(fname, e.field), e.reason) from None
        return cls(**values)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(spec.equal(getattr(self, f), getattr(other, f)) for f, spec in self.SCHEMA.items())

    __hash__ = None  # type: ignore[assignment]

    def replace(self, **changes: Any) -> Any:
        """A validated copy with some fields changed (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]


_REGISTRY: dict[str, type[Message]] = {}


class Message(Struct):
    """Base of top-level messages: the wire map also carries ``"v"`` and ``"type"``."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.__name__ in _REGISTRY:
            raise TypeError(f"message type {cls.__name__} registered twice")
        _REGISTRY[cls.__name__] = cls

    def to_wire(self) -> dict[str, Any]:
        out: dict[str, Any] = {"v": SCHEMA_VERSION, "type": type(self).__name__}
        out.update(self._to_wire_fields())
        return out

    @classmethod
    def from_wire(cls, w: Any, limits: Limits = DEFAULT_LIMITS) -> Any:
        return cls._from_wire(w, limits, skip=("v", "type"))


def message_types() -> dict[str, type[Message]]:
    """All registered message classes by wire type name."""
    return dict(_REGISTRY)


def field_docs(cls: type) -> dict[str, str]:
    """Docstrings written under the fields of a dataclass (and its bases), by field name."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr)
                and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)
            ):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    for f in dataclasses.fields(cls):
        if "help" in f.metadata:
            docs[f.name] = str(f.metadata["help"])
    return docs
