"""Run config: exact round trips and strict decoding of the msgpack map."""

from __future__ import annotations

import dataclasses
import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.errors import INT64_MAX, ProtocolError
from dfd.protocol.runconfig import (
    FIELDS,
    MAX_RUN_CONFIG_BYTES,
    RunConfig,
    decode_run_config,
    encode_run_config,
)
from tests.protocol.fuzz import mutate

PAPER = RunConfig(
    run_id="hopper-124",
    incarnation=2**62 + 17,
    env_id="Hopper-v5",
    env_kwargs={"terminate_when_unhealthy": True, "ctrl_cost_weight": 1e-3, "frame_skip": 4},
    policy_kind="gaussian-mlp",
    hidden=(64, 64),
    sigma=0.02,
    method="dfd",
    noise_seed=123,
    noise_size=2**26,
    noise_digest="a762fcf10c2a1fe7a9b03d006dcda221",
    eval_episodes=10,
    eval_every=1,
    obs_clip=5.0,
    obs_stat_every_s=1.0,
    max_staleness=20,
    batch_size=40,
)

kwarg_values = (
    st.booleans()
    | st.integers(-(2**63), 2**63 - 1)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20)
)
configs = st.builds(
    RunConfig,
    run_id=st.from_regex(r"\A[A-Za-z0-9_-]{1,64}\Z"),
    incarnation=st.integers(0, INT64_MAX),
    env_id=st.text(min_size=1, max_size=40),
    env_kwargs=st.dictionaries(
        st.from_regex(r"\A[a-z_][a-z0-9_]{0,20}\Z"), kwarg_values, max_size=5
    ),
    policy_kind=st.sampled_from(["gaussian-mlp", "mlp", "linear"]),
    hidden=st.lists(st.integers(1, 1024), max_size=4).map(tuple),
    sigma=st.floats(min_value=1e-6, max_value=10),
    method=st.sampled_from(["dfd", "fd", "es", "ars"]),
    noise_seed=st.integers(0, INT64_MAX),
    noise_size=st.integers(1, 2**32),
    noise_digest=st.from_regex(r"\A[0-9a-f]{32}\Z"),
    eval_episodes=st.integers(0, 1000),
    eval_every=st.integers(1, 1000),
    obs_clip=st.floats(min_value=0.1, max_value=100),
    obs_stat_every_s=st.floats(min_value=0.01, max_value=60),
    max_staleness=st.integers(0, 1000),
    batch_size=st.integers(1, 10000),
)


def _same(a: RunConfig, b: RunConfig) -> bool:
    # Compare kwarg types too: True == 1 == 1.0 in Python, but not on the wire.
    types = {k: type(v) for k, v in a.env_kwargs.items()}
    return a == b and types == {k: type(v) for k, v in b.env_kwargs.items()}


@settings(max_examples=200, deadline=None)
@given(configs)
def test_round_trip_is_exact(cfg: RunConfig) -> None:
    data = encode_run_config(cfg)
    assert _same(decode_run_config(data), cfg)
    m = msgpack.unpackb(data)
    assert sorted(m) == sorted(FIELDS)
    assert m["hidden"] == list(cfg.hidden)


def test_paper_config_round_trip_and_fields() -> None:
    assert _same(decode_run_config(encode_run_config(PAPER)), PAPER)
    assert FIELDS == (
        "run_id",
        "incarnation",
        "env_id",
        "env_kwargs",
        "policy_kind",
        "hidden",
        "sigma",
        "method",
        "noise_seed",
        "noise_size",
        "noise_digest",
        "eval_episodes",
        "eval_every",
        "obs_clip",
        "obs_stat_every_s",
        "max_staleness",
        "batch_size",
    )


def test_constructor_normalizes_types() -> None:
    cfg = dataclasses.replace(PAPER, sigma=1, hidden=[32, 16], obs_clip=5)
    assert cfg.sigma == 1.0 and type(cfg.sigma) is float and cfg.hidden == (32, 16)


def _encoded(**changes: object) -> bytes:
    m = msgpack.unpackb(encode_run_config(PAPER))
    for k, v in changes.items():
        if v is _DROP:
            del m[k]
        else:
            m[k] = v
    return msgpack.packb(m, use_bin_type=True)


_DROP = object()


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"batch_size": _DROP}, "missing batch_size"),
        ({"extra": 1}, "unknown extra"),
        ({"run_id": "a/b"}, "run id"),
        ({"run_id": 7}, "run id"),
        ({"incarnation": -1}, "incarnation"),
        ({"incarnation": True}, "incarnation must be an int"),
        ({"incarnation": 1.0}, "incarnation must be an int"),
        ({"env_id": ""}, "env_id"),
        ({"env_id": b"Hopper-v5"}, "env_id must be a str"),
        ({"env_kwargs": [1]}, "env_kwargs must be a map"),
        ({"env_kwargs": {"not an identifier": 1}}, "identifiers"),
        ({"env_kwargs": {"x": None}}, "int, float, bool or str"),
        ({"env_kwargs": {"x": [1]}}, "int, float, bool or str"),
        ({"env_kwargs": {"x": {"y": 1}}}, "int, float, bool or str"),
        ({"env_kwargs": {"x": math.nan}}, "finite"),
        ({"env_kwargs": {"x": b"raw"}}, "int, float, bool or str"),
        ({"policy_kind": "cnn"}, "policy_kind must be one of"),
        ({"hidden": 64}, "hidden must be an array"),
        ({"hidden": [64, 0]}, "hidden width"),
        ({"hidden": [64, True]}, "hidden width must be an int"),
        ({"hidden": [64.0]}, "hidden width must be an int"),
        ({"sigma": 0.0}, "sigma must be > 0"),
        ({"sigma": -0.02}, "sigma must be > 0"),
        ({"sigma": math.inf}, "sigma must be a finite"),
        ({"sigma": "0.02"}, "sigma must be a number"),
        ({"sigma": False}, "sigma must be a number"),
        ({"method": "ppo"}, "method must be one of"),
        ({"noise_seed": -1}, "noise_seed"),
        ({"noise_size": 0}, "noise_size"),
        ({"noise_size": 2**40}, "noise_size"),
        ({"noise_digest": "A762FCF10C2A1FE7A9B03D006DCDA221"}, "noise_digest"),
        ({"noise_digest": "a762fcf1"}, "noise_digest"),
        ({"noise_digest": 17}, "noise_digest"),
        ({"eval_episodes": -1}, "eval_episodes"),
        ({"eval_every": 0}, "eval_every"),
        ({"obs_clip": 0}, "obs_clip"),
        ({"obs_stat_every_s": -1.0}, "obs_stat_every_s"),
        ({"max_staleness": -1}, "max_staleness"),
        ({"batch_size": 0}, "batch_size"),
        ({"batch_size": 40.0}, "batch_size must be an int"),
    ],
)
def test_invalid_fields_rejected(changes: dict, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        decode_run_config(_encoded(**changes))


def test_int_accepted_for_float_fields() -> None:
    cfg = decode_run_config(_encoded(sigma=1, obs_clip=5))
    assert type(cfg.sigma) is float and cfg.sigma == 1.0 and cfg.obs_clip == 5.0


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (msgpack.packb([1, 2]), "expected a map"),
        (encode_run_config(PAPER) + b"\x00", "trailing bytes"),
        (encode_run_config(PAPER)[:-1], "not a valid msgpack"),
        (b"\x80" + b"\x00" * MAX_RUN_CONFIG_BYTES, "over the limit"),
        (msgpack.packb({1: 2}), "not a valid msgpack"),
        (b"", "empty"),
    ],
)
def test_malformed_configs_rejected(data: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        decode_run_config(data)


def _decode_or_reject(data: bytes) -> None:
    try:
        cfg = decode_run_config(data)
    except ProtocolError:
        return
    assert isinstance(cfg, RunConfig)


@settings(max_examples=1000, deadline=None)
@given(st.binary(max_size=120))
def test_arbitrary_bytes_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)


BASES = [
    encode_run_config(PAPER),
    encode_run_config(dataclasses.replace(PAPER, env_kwargs={}, hidden=(), method="es")),
    encode_run_config(
        dataclasses.replace(PAPER, policy_kind="linear", incarnation=0, env_kwargs={"s": "x"})
    ),
]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    # Structure comes from the byte operations; random configs are covered by the round trip.
    data = bytearray(draw(st.sampled_from(BASES)))
    return mutate(draw, bytes(data))


@settings(max_examples=1000, deadline=None)
@given(mutated())
def test_mutated_configs_only_protocol_error(data: bytes) -> None:
    _decode_or_reject(data)
