"""Golden vectors written by the Rust tests (proto/tests/golden.rs →
proto/tests/fixtures/golden.json): every vector decodes to its JSON value and re-encodes
byte for byte, and the JSON value encodes to the same bytes."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from foresight_client import codec
from foresight_client.codec import PROTOCOL_VERSION, CodecError
from foresight_client.messages import MESSAGES, ActRequest, ErrorCode, Transition, TransitionBatch

from conftest import GOLDEN


def _load() -> dict[str, Any]:
    if not GOLDEN.exists():
        pytest.fail(f"golden fixtures missing at {GOLDEN} (written by proto/tests/golden.rs)")
    return json.loads(GOLDEN.read_text())  # type: ignore[no-any-return]


FIXTURES = _load()


def _type_of(name: str) -> type:
    t = name.split("_")[0]
    assert t in MESSAGES, f"vector {name}: unknown message type {t}"
    return MESSAGES[t]


def _same(a: Any, b: Any) -> bool:
    """Equal, with floats compared as f32."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return bool(np.float32(a) == np.float32(b))
    return bool(a == b)


def test_protocol_version_and_error_codes_match() -> None:
    assert FIXTURES["protocol_version"] == PROTOCOL_VERSION
    assert {c["code"]: c["name"] for c in FIXTURES["error_codes"]} == {
        c.value: c.wire_name for c in ErrorCode
    }


@pytest.mark.parametrize("vector", FIXTURES["vectors"], ids=lambda v: v["name"])
def test_golden_vector_round_trips_byte_for_byte(vector: dict[str, Any]) -> None:
    cls = _type_of(vector["name"])
    raw = bytes.fromhex(vector["hex"])
    msg: Any = codec.decode(cls, raw)
    assert codec.encode(msg) == raw, "decode → encode changed the bytes"
    assert _same(codec.to_json(msg), vector["value"]), "decoded value differs from the fixture"
    from_value: Any = codec.from_json(cls, vector["value"])
    assert codec.encode(from_value) == raw, "the fixture's value encodes to other bytes"


def test_every_message_type_has_a_vector() -> None:
    covered = {v["name"].split("_")[0] for v in FIXTURES["vectors"]}
    assert covered == set(MESSAGES)


def test_decode_rejects_bad_payloads() -> None:
    raw = codec.encode(ActRequest(episode=7, step=3, observation=[1.0, 0.0, -0.5]))
    with pytest.raises(CodecError, match="version"):
        codec.decode(ActRequest, b"\x63\x00" + raw[2:])
    with pytest.raises(CodecError, match="trailing|payload has"):
        codec.decode(ActRequest, raw + b"\x00")
    with pytest.raises(CodecError):
        codec.decode(ActRequest, raw[:-1])
    with pytest.raises(CodecError):
        codec.decode(ActRequest, b"\x01")
    huge = bytearray(raw)
    huge[14:22] = (2**64 - 1).to_bytes(8, "little")
    with pytest.raises(CodecError, match="longer than the payload"):
        codec.decode(ActRequest, bytes(huge))


def test_numpy_vectors_encode_like_lists() -> None:
    t = Transition(0, 1, np.array([1.0, 2.0], np.float32), np.array([0.5]), -1.5, [3.0, 4.0])
    u = Transition(0, 1, [1.0, 2.0], [0.5], -1.5, [3.0, 4.0])
    assert codec.encode(TransitionBatch([t])) == codec.encode(TransitionBatch([u]))
    with pytest.raises(CodecError):
        codec.encode(Transition(0, -1, [], [], 0.0, []))
    with pytest.raises(CodecError):
        codec.encode(Transition(0, 0, [1e39], [], 0.0, []))
