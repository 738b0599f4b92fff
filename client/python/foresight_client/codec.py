"""The Foresight wire codec, written from the layout documented in the ``proto`` crate.

Every payload is one message in bincode's *legacy* layout:

============================  ==================================================
Rust type                     bytes on the wire
============================  ==================================================
``u8``/``u16``/``u32``/``u64``  1, 2, 4, 8 bytes, little-endian
``bool``                      1 byte, ``0`` or ``1``
``f32``                       4 bytes, IEEE-754 binary32, little-endian
``String``                    ``u64`` byte length, then UTF-8 bytes
``Vec<T>``                    ``u64`` element count, then the elements
``Option<T>``                 ``u8`` tag (0 none, 1 some), then ``T`` if present
enum                          ``u32`` variant index, then the variant's fields
struct                        its fields in declaration order
============================  ==================================================

Every message starts with ``version: u16`` (:data:`PROTOCOL_VERSION`), and a payload must
be consumed exactly.

This module holds the primitive *wire types* (:data:`U8` … :class:`Vec`, :class:`Opt`,
:class:`Enum`, :class:`Struct`, :class:`Union`), each able to encode, decode and convert to
and from the JSON form the Rust side's ``serde_json`` writes (used by the golden fixtures
and by spec files). The messages themselves are in :mod:`foresight_client.messages`.
"""

from __future__ import annotations

import dataclasses
import enum
import struct
from typing import Any, ClassVar, Protocol, Sequence, TypeVar

import numpy as np

PROTOCOL_VERSION: int = 5
"""The protocol version every message carries in its first two bytes."""

MAX_PAYLOAD_BYTES: int = 16 * 1024 * 1024
"""Largest payload the daemon accepts (16 MiB)."""

MAX_BATCH_TRANSITIONS: int = 4096
"""Largest number of transitions in one ``TransitionBatch``."""


class CodecError(ValueError):
    """A value cannot be encoded, or bytes do not decode."""


class Reader:
    """A cursor over a payload."""

    def __init__(self, data: bytes) -> None:
        self.data = memoryview(data)
        self.pos = 0

    def take(self, n: int) -> memoryview:
        """Returns the next ``n`` bytes, or raises :class:`CodecError` at the end."""
        if n < 0 or self.pos + n > len(self.data):
            raise CodecError(
                f"payload ends at byte {len(self.data)}, needed {n} more from byte {self.pos}"
            )
        out = self.data[self.pos : self.pos + n]
        self.pos += n
        return out

    def remaining(self) -> int:
        """Bytes not read yet."""
        return len(self.data) - self.pos


class WireType(Protocol):
    """What every wire type can do."""

    def encode(self, out: bytearray, value: Any) -> None:
        """Appends the encoding of ``value`` to ``out``."""

    def decode(self, r: Reader) -> Any:
        """Reads one value."""

    def to_json(self, value: Any) -> Any:
        """The value in serde_json's form."""

    def from_json(self, j: Any) -> Any:
        """The value from serde_json's form."""


class _Int:
    def __init__(self, fmt: str, name: str) -> None:
        self.st = struct.Struct(fmt)
        self.name = name

    def encode(self, out: bytearray, value: Any) -> None:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise CodecError(f"{self.name} expects an integer, got {value!r}")
        try:
            out += self.st.pack(int(value))
        except struct.error as e:
            raise CodecError(f"{value!r} does not fit a {self.name}: {e}") from None

    def decode(self, r: Reader) -> int:
        return int(self.st.unpack(r.take(self.st.size))[0])

    def to_json(self, value: Any) -> Any:
        return int(value)

    def from_json(self, j: Any) -> Any:
        return int(j)


class _F32:
    def encode(self, out: bytearray, value: Any) -> None:
        try:
            out += struct.pack("<f", float(value))
        except (OverflowError, TypeError, ValueError) as e:
            raise CodecError(f"{value!r} is not an f32: {e}") from None

    def decode(self, r: Reader) -> float:
        return float(struct.unpack("<f", r.take(4))[0])

    def to_json(self, value: Any) -> Any:
        return float(value)

    def from_json(self, j: Any) -> Any:
        return float(np.float32(j))


class _Bool:
    def encode(self, out: bytearray, value: Any) -> None:
        out.append(1 if value else 0)

    def decode(self, r: Reader) -> bool:
        b = r.take(1)[0]
        if b > 1:
            raise CodecError(f"bool byte is {b}, expected 0 or 1")
        return b == 1

    def to_json(self, value: Any) -> Any:
        return bool(value)

    def from_json(self, j: Any) -> Any:
        return bool(j)


U8 = _Int("<B", "u8")
U16 = _Int("<H", "u16")
U32 = _Int("<I", "u32")
U64 = _Int("<Q", "u64")
F32 = _F32()
BOOL = _Bool()


class _Str:
    def encode(self, out: bytearray, value: Any) -> None:
        if not isinstance(value, str):
            raise CodecError(f"expected a string, got {value!r}")
        b = value.encode("utf-8")
        out += struct.pack("<Q", len(b))
        out += b

    def decode(self, r: Reader) -> str:
        n = U64.decode(r)
        try:
            return bytes(r.take(n)).decode("utf-8")
        except UnicodeDecodeError as e:
            raise CodecError(f"string is not UTF-8: {e}") from None

    def to_json(self, value: Any) -> Any:
        return value

    def from_json(self, j: Any) -> Any:
        return str(j)


STR = _Str()


class Vec:
    """``Vec<T>``: ``u64`` count, then the elements. ``Vec(F32)`` and ``Vec(U32)`` accept
    any sequence or numpy array and decode to a list of Python numbers."""

    def __init__(self, item: WireType) -> None:
        self.item = item
        self._np = {id(F32): "<f4", id(U32): "<u4"}.get(id(item))

    def encode(self, out: bytearray, value: Any) -> None:
        if self._np is not None:
            try:
                raw = np.asarray(value, dtype=np.float64 if self._np == "<f4" else None)
            except (TypeError, ValueError) as e:
                raise CodecError(f"expected a vector of numbers, got {value!r}: {e}") from None
            if raw.ndim != 1:
                raise CodecError(f"expected a 1-D vector, got shape {raw.shape}")
            if self._np == "<u4" and raw.size and (
                raw.dtype.kind not in "iu" or raw.min() < 0 or raw.max() > 0xFFFFFFFF
            ):
                raise CodecError(f"{value!r} is not a vector of u32")
            if self._np == "<f4":
                with np.errstate(over="ignore"):
                    arr = raw.astype("<f4")
                if np.any(np.isinf(arr) & np.isfinite(raw)):
                    raise CodecError(f"{value!r} has values outside the f32 range")
            else:
                arr = raw.astype("<u4")
            out += struct.pack("<Q", arr.size)
            out += arr.tobytes()
            return
        out += struct.pack("<Q", len(value))
        for v in value:
            self.item.encode(out, v)

    def decode(self, r: Reader) -> list[Any]:
        n = U64.decode(r)
        if self._np is not None:
            if n > r.remaining() // 4:
                raise CodecError(f"vector of {n} elements is longer than the payload")
            return np.frombuffer(r.take(4 * n), dtype=self._np).tolist()
        if n > r.remaining():
            raise CodecError(f"vector of {n} elements is longer than the payload")
        return [self.item.decode(r) for _ in range(n)]

    def to_json(self, value: Any) -> Any:
        return [self.item.to_json(v) for v in value]

    def from_json(self, j: Any) -> Any:
        return [self.item.from_json(v) for v in j]


class Opt:
    """``Option<T>``: ``u8`` tag then the value; ``None`` in Python."""

    def __init__(self, item: WireType) -> None:
        self.item = item

    def encode(self, out: bytearray, value: Any) -> None:
        if value is None:
            out.append(0)
        else:
            out.append(1)
            self.item.encode(out, value)

    def decode(self, r: Reader) -> Any:
        tag = r.take(1)[0]
        if tag == 0:
            return None
        if tag == 1:
            return self.item.decode(r)
        raise CodecError(f"option tag is {tag}, expected 0 or 1")

    def to_json(self, value: Any) -> Any:
        return None if value is None else self.item.to_json(value)

    def from_json(self, j: Any) -> Any:
        return None if j is None else self.item.from_json(j)


E = TypeVar("E", bound="WireEnum")


class WireEnum(enum.IntEnum):
    """A field-less Rust enum: ``u32`` variant index on the wire, its snake_case name in
    JSON (``ActMode.AUTO`` ↔ ``"auto"``)."""

    @property
    def wire_name(self) -> str:
        """The snake_case name serde uses."""
        return self.name.lower()

    @classmethod
    def parse(cls: type[E], v: Any) -> E:
        """From an instance, an index or a (case-insensitive) name."""
        if isinstance(v, cls):
            return v
        if isinstance(v, str):
            try:
                return cls[v.upper()]
            except KeyError:
                names = ", ".join(m.wire_name for m in cls)
                raise CodecError(f"{v!r} is not one of {names}") from None
        return cls(int(v))


class Enum:
    """Wire type of a :class:`WireEnum`."""

    def __init__(self, cls: type[WireEnum]) -> None:
        self.cls = cls

    def encode(self, out: bytearray, value: Any) -> None:
        try:
            v = self.cls.parse(value)
        except ValueError as e:
            raise CodecError(str(e)) from None
        out += struct.pack("<I", int(v))

    def decode(self, r: Reader) -> WireEnum:
        i = U32.decode(r)
        try:
            return self.cls(i)
        except ValueError:
            raise CodecError(f"{i} is not a variant of {self.cls.__name__}") from None

    def to_json(self, value: Any) -> Any:
        return self.cls.parse(value).wire_name

    def from_json(self, j: Any) -> Any:
        return self.cls.parse(j)


class Wire:
    """Base of the message dataclasses: ``__wire__`` lists ``(field, wire type)`` in wire
    order."""

    __wire__: ClassVar[tuple[tuple[str, WireType], ...]] = ()


W = TypeVar("W", bound=Wire)


class Struct:
    """Wire type of a :class:`Wire` dataclass: its fields in order."""

    def __init__(self, cls: type[Wire]) -> None:
        self.cls = cls

    def encode(self, out: bytearray, value: Any) -> None:
        if not isinstance(value, self.cls):
            raise CodecError(f"expected a {self.cls.__name__}, got {type(value).__name__}")
        for name, t in self.cls.__wire__:
            try:
                t.encode(out, getattr(value, name))
            except CodecError as e:
                raise CodecError(f"{self.cls.__name__}.{name}: {e}") from None

    def decode(self, r: Reader) -> Any:
        kw = {}
        for name, t in self.cls.__wire__:
            try:
                kw[name] = t.decode(r)
            except CodecError as e:
                raise CodecError(f"{self.cls.__name__}.{name}: {e}") from None
        return self.cls(**kw)

    def to_json(self, value: Any) -> Any:
        return {name: t.to_json(getattr(value, name)) for name, t in self.cls.__wire__}

    def from_json(self, j: Any) -> Any:
        if not isinstance(j, dict):
            raise CodecError(f"{self.cls.__name__} expects an object, got {j!r}")
        known = {name for name, _ in self.cls.__wire__}
        unknown = set(j) - known
        if unknown:
            raise CodecError(f"{self.cls.__name__} has no field(s) {sorted(unknown)}")
        kw = {name: t.from_json(j[name]) for name, t in self.cls.__wire__ if name in j}
        return self.cls(**kw)


class Union:
    """A Rust enum with data: ``u32`` variant index, then the variant's fields. Each
    variant is a :class:`Wire` dataclass; a variant without fields has an empty
    ``__wire__`` and is written in JSON as its bare name, the others as
    ``{name: {fields}}``."""

    def __init__(self, name: str, variants: Sequence[tuple[str, type[Wire]]]) -> None:
        self.name = name
        self.variants = list(variants)

    def _index(self, value: Any) -> int:
        for i, (_, cls) in enumerate(self.variants):
            if type(value) is cls:
                return i
        names = ", ".join(c.__name__ for _, c in self.variants)
        raise CodecError(f"{self.name} must be one of {names}, got {type(value).__name__}")

    def encode(self, out: bytearray, value: Any) -> None:
        i = self._index(value)
        out += struct.pack("<I", i)
        Struct(self.variants[i][1]).encode(out, value)

    def decode(self, r: Reader) -> Any:
        i = U32.decode(r)
        if i >= len(self.variants):
            raise CodecError(f"{i} is not a variant of {self.name}")
        return Struct(self.variants[i][1]).decode(r)

    def to_json(self, value: Any) -> Any:
        i = self._index(value)
        name, cls = self.variants[i]
        if not cls.__wire__:
            return name
        return {name: Struct(cls).to_json(value)}

    def from_json(self, j: Any) -> Any:
        body: dict[str, Any]
        if isinstance(j, str):
            name, body = j, {}
        elif isinstance(j, dict) and len(j) == 1:
            name, body = next(iter(j.items()))
        else:
            raise CodecError(f"{self.name} expects a name or {{name: {{...}}}}, got {j!r}")
        for vname, cls in self.variants:
            if vname == name:
                return Struct(cls).from_json(body)
        names = ", ".join(n for n, _ in self.variants)
        raise CodecError(f"{name!r} is not a variant of {self.name} ({names})")


def encode(msg: Wire) -> bytes:
    """Encodes a message (a :class:`Wire` dataclass)."""
    out = bytearray()
    Struct(type(msg)).encode(out, msg)
    return bytes(out)


def decode(cls: type[W], data: bytes) -> W:
    """Decodes a ``cls`` message, checking the version and that every byte is used."""
    if len(data) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"{cls.__name__} payload is {len(data)} bytes, over the limit")
    if len(data) < 2:
        raise CodecError(f"{cls.__name__} payload is {len(data)} bytes, too short for a version")
    version = struct.unpack_from("<H", data)[0]
    if version != PROTOCOL_VERSION and cls.__wire__[:1] == (("version", U16),):
        raise CodecError(
            f"{cls.__name__} has protocol version {version}, this client speaks {PROTOCOL_VERSION}"
        )
    r = Reader(data)
    msg = Struct(cls).decode(r)
    if r.remaining():
        raise CodecError(
            f"{cls.__name__} decoded from {r.pos} bytes but the payload has {len(data)}"
        )
    return msg  # type: ignore[no-any-return]


def to_json(msg: Wire) -> dict[str, Any]:
    """The message as the Rust side's ``serde_json`` writes it."""
    return Struct(type(msg)).to_json(msg)  # type: ignore[no-any-return]


def from_json(cls: type[W], j: dict[str, Any]) -> W:
    """A message from its ``serde_json`` form (missing fields take their defaults)."""
    return Struct(cls).from_json(j)  # type: ignore[no-any-return]


def replace(msg: W, **changes: Any) -> W:
    """A copy of a message with some fields changed."""
    return dataclasses.replace(msg, **changes)  # type: ignore[type-var]
