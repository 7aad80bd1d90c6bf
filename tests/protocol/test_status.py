"""Status reports: exact round trips and strict decoding (worker and learner status)."""

from __future__ import annotations

import dataclasses

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.errors import INT64_MAX, ProtocolError
from dfd.protocol.status import (
    LEARNER_FIELDS,
    MAX_LEARNER_STATUS_BYTES,
    MAX_STATUS_BYTES,
    LearnerStatus,
    WorkerStatus,
    decode_learner_status,
    decode_status,
    encode_learner_status,
    encode_status,
)
from tests.protocol.fuzz import mutate

HOPPER = LearnerStatus(
    incarnation=2**62 + 5,
    env_id="Hopper-v5",
    method="dfd",
    update=1398,
    timesteps=3_000_120,
    total_timesteps=50_000_000,
    updates_per_s=11.5,
    rate_window_s=10.0,
    eval_return=3392.25,
    eval_update=1395,
    eval_timesteps=2_990_004,
    workers=4,
    wall_s=118.25,
)

counts = st.integers(0, INT64_MAX)
rates = st.floats(min_value=0.0, max_value=1e12, allow_nan=False)


@st.composite
def learner_statuses(draw: st.DrawFn) -> LearnerStatus:
    update = draw(counts)
    evaluated = draw(st.booleans())
    return LearnerStatus(
        incarnation=draw(counts),
        env_id=draw(st.text(min_size=1, max_size=256)),
        method=draw(st.sampled_from(["dfd", "fd", "es"])),
        update=update,
        timesteps=draw(counts),
        total_timesteps=draw(st.integers(1, INT64_MAX)),
        updates_per_s=draw(rates),
        rate_window_s=draw(rates),
        eval_return=draw(st.floats(allow_nan=False, allow_infinity=False)) if evaluated else None,
        eval_update=draw(st.integers(0, update)) if evaluated else None,
        eval_timesteps=draw(counts) if evaluated else None,
        workers=draw(counts),
        wall_s=draw(rates),
    )


worker_statuses = st.builds(
    WorkerStatus,
    busy=st.floats(0.0, 1.0),
    env_steps=counts,
    rss=counts,
    envs=st.integers(0, 2**31),
    episodes=counts,
)


@settings(max_examples=300)
@given(learner_statuses())
def test_learner_status_round_trips_exactly(status: LearnerStatus) -> None:
    data = encode_learner_status(status)
    assert len(data) <= MAX_LEARNER_STATUS_BYTES
    assert decode_learner_status(data) == status


def test_learner_status_before_the_first_evaluation() -> None:
    status = dataclasses.replace(HOPPER, eval_return=None, eval_update=None, eval_timesteps=None)
    assert decode_learner_status(encode_learner_status(status)) == status


@settings(max_examples=300)
@given(worker_statuses)
def test_worker_status_round_trips_exactly(status: WorkerStatus) -> None:
    data = encode_status(status)
    assert len(data) <= MAX_STATUS_BYTES
    assert decode_status(data) == status


@settings(max_examples=1000)
@given(st.binary(max_size=2 * MAX_LEARNER_STATUS_BYTES))
def test_any_bytes_decode_or_raise_protocol_error(data: bytes) -> None:
    for decode in (decode_learner_status, decode_status):
        try:
            value = decode(data)
        except ProtocolError:
            continue
        assert isinstance(value, (LearnerStatus, WorkerStatus))


def _evalless() -> bytes:
    return encode_learner_status(
        dataclasses.replace(HOPPER, eval_return=None, eval_update=None, eval_timesteps=None)
    )


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    base = draw(st.sampled_from([encode_learner_status(HOPPER), _evalless()]))
    return mutate(draw, base)


@settings(max_examples=1000)
@given(mutated())
def test_mutated_encodings_decode_to_a_valid_status_or_raise(data: bytes) -> None:
    try:
        value = decode_learner_status(data)
    except ProtocolError:
        return
    # whatever decodes is a status its own constructor accepts, and encodes back to itself
    assert decode_learner_status(encode_learner_status(value)) == value


def _with(**changes: object) -> bytes:
    m = {k: getattr(HOPPER, k) for k in LEARNER_FIELDS}
    m.update(changes)
    return msgpack.packb(m, use_bin_type=True)


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (_with(update=True), "update"),
        (_with(updates_per_s=-1.0), "updates_per_s"),
        (_with(wall_s=float("nan")), "wall_s"),
        (_with(timesteps=-3), "timesteps"),
        (_with(timesteps=1.5), "timesteps"),
        (_with(method="ppo"), "method"),
        (_with(env_id=""), "env_id"),
        (_with(eval_update=None), "all set or all nil"),
        (_with(eval_update=HOPPER.update + 1), "after the current update"),
        (_with(extra=1), "unknown"),
        (msgpack.packb({k: getattr(HOPPER, k) for k in LEARNER_FIELDS[:-1]}), "missing"),
        (msgpack.packb("Hopper-v5"), "expected a map"),
        (msgpack.packb([1, 2, 3]), "not a valid msgpack"),
        (encode_learner_status(HOPPER) + b"\x00", "trailing"),
        (b"", "empty"),
        (b"\x80" * (MAX_LEARNER_STATUS_BYTES + 1), "limit"),
        (_with(env_id="x" * 257), "env_id"),
    ],
)
def test_invalid_learner_status_is_rejected_with_a_reason(payload: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        decode_learner_status(payload)


def test_encoder_refuses_what_is_not_a_learner_status() -> None:
    with pytest.raises(ProtocolError):
        encode_learner_status({"update": 1})  # type: ignore[arg-type]
    with pytest.raises(ProtocolError):
        dataclasses.replace(HOPPER, workers=-1)
