"""Zenoh key expressions: exact names, valid for Zenoh itself, and strict parsing."""

from __future__ import annotations

import re

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.errors import INT64_MAX, ProtocolError
from dfd.protocol.keys import (
    DISCOVER_CONFIG,
    DISCOVER_LEARNER_STATUS,
    DISCOVER_WORKER_STATUS,
    RELAY_ALL,
    Keys,
    parse_relay_key,
    parse_results_key,
    parse_results_key_worker,
    run_id_of_key,
    validate_run_id,
    validate_worker_id,
)

run_ids = st.from_regex(r"\A[A-Za-z0-9_-]{1,64}\Z")
worker_ids = st.from_regex(r"\A[A-Za-z0-9_.-]{1,128}\Z")
incarnations = st.integers(0, INT64_MAX)


def _ke(key: str) -> zenoh.KeyExpr:
    """Zenoh's own parser: raises on an invalid key expression."""
    ke = zenoh.KeyExpr(key)
    assert str(ke) == key  # already canonical
    return ke


def test_every_key_is_named_as_documented() -> None:
    k = Keys("hopper-124")
    assert k.theta == "dfd/hopper-124/theta"
    assert k.latest_theta == "dfd/hopper-124/latest_theta"
    assert k.config == "dfd/hopper-124/config"
    assert k.results == "dfd/hopper-124/results"
    assert k.results_all == "dfd/hopper-124/results/**"
    assert k.results_for(42, "host-1-0") == "dfd/hopper-124/results/42/host-1-0"
    assert parse_results_key_worker(k.results_for(42, "host-1-0")) == (42, "host-1-0")
    assert parse_results_key_worker(k.results_for(42)) == (42, None)
    assert k.results_for(42) == "dfd/hopper-124/results/42"
    assert k.obs_stats == "dfd/hopper-124/obs_stats"
    assert k.workers == "dfd/hopper-124/workers/*"
    assert k.worker("node-1.lan-77") == "dfd/hopper-124/workers/node-1.lan-77"
    assert k.status_all == "dfd/hopper-124/status/*"
    assert k.status("node-1-77") == "dfd/hopper-124/status/node-1-77"
    assert k.control == "dfd/hopper-124/control"
    assert k.eval == "dfd/hopper-124/eval"
    assert DISCOVER_CONFIG == "dfd/*/config"
    assert k.learner_status == "dfd/hopper-124/learner_status"
    assert DISCOVER_LEARNER_STATUS == "dfd/*/learner_status"
    assert DISCOVER_WORKER_STATUS == "dfd/*/status/*"
    assert k.relay_for(42, 3) == "dfd/hopper-124/relay/42/3"
    assert RELAY_ALL == "dfd/*/relay/*/*"


@settings(max_examples=300, deadline=None)
@given(run_ids, incarnations, worker_ids)
def test_keys_are_valid_zenoh_key_expressions_that_match_as_intended(
    run_id: str, incarnation: int, worker_id: str
) -> None:
    k = Keys(run_id)
    singles = [k.theta, k.latest_theta, k.config, k.obs_stats, k.control, k.eval]
    singles += [k.learner_status]
    singles += [k.results_for(incarnation), k.worker(worker_id), k.status(worker_id)]
    for key in singles:
        assert "*" not in key and key.startswith(f"dfd/{run_id}/")
        _ke(key)
    assert _ke(k.results_all).includes(_ke(k.results_for(incarnation)))
    assert _ke(k.workers).includes(_ke(k.worker(worker_id)))
    assert _ke(k.status_all).includes(_ke(k.status(worker_id)))
    assert _ke(DISCOVER_CONFIG).includes(_ke(k.config))
    assert _ke(DISCOVER_LEARNER_STATUS).includes(_ke(k.learner_status))
    assert _ke(DISCOVER_WORKER_STATUS).includes(_ke(k.status(worker_id)))
    # the status view's wildcards see nothing of θ, results or the config
    for other in (k.theta, k.latest_theta, k.config, k.results_for(incarnation)):
        assert not _ke(DISCOVER_LEARNER_STATUS).intersects(_ke(other))
        assert not _ke(DISCOVER_WORKER_STATUS).intersects(_ke(other))
    # Wildcards stay inside their own channel and run.
    for other in (k.theta, k.obs_stats, k.worker(worker_id), k.config):
        assert not _ke(k.results_all).intersects(_ke(other))
    assert not _ke(k.workers).intersects(_ke(k.status(worker_id)))
    other_run = Keys(run_id + "x" if len(run_id) < 64 else run_id[:-1])
    assert not _ke(k.results_all).intersects(_ke(other_run.results_for(incarnation)))
    # a host relay's keys reach the relay only: no learner or status view subscribes to them
    relay = _ke(k.relay_for(incarnation, 65535))
    assert _ke(RELAY_ALL).includes(relay)
    for sub in (k.results_all, k.status_all, k.workers, DISCOVER_WORKER_STATUS, k.obs_stats):
        assert not _ke(sub).intersects(relay)
    for other in (k.results_for(incarnation, worker_id), k.status(worker_id), k.theta):
        assert not _ke(RELAY_ALL).intersects(_ke(other))


@settings(max_examples=200, deadline=None)
@given(run_ids, incarnations, st.integers(0, 2**16 - 1))
def test_relay_key_round_trip(run_id: str, incarnation: int, slot: int) -> None:
    assert parse_relay_key(Keys(run_id).relay_for(incarnation, slot)) == (
        run_id,
        incarnation,
        slot,
    )


@pytest.mark.parametrize(
    "key",
    [
        "dfd/r/relay/1/65536",
        "dfd/r/relay/1/-1",
        "dfd/r/relay/01/0",
        "dfd/r/relay/1",
        "dfd/r/relay/1/0/x",
        "dfd/r/results/1/0",
        "dfd/r!/relay/1/0",
    ],
)
def test_malformed_relay_keys_rejected(key: str) -> None:
    with pytest.raises(ProtocolError):
        parse_relay_key(key)


@pytest.mark.parametrize("slot", [-1, 65536, True, 1.0, "1"])
def test_relay_for_rejects_bad_slots(slot: object) -> None:
    with pytest.raises(ProtocolError):
        Keys("r").relay_for(1, slot)  # type: ignore[arg-type]


@settings(max_examples=200, deadline=None)
@given(run_ids, incarnations)
def test_results_key_round_trip(run_id: str, incarnation: int) -> None:
    k = Keys(run_id)
    key = k.results_for(incarnation)
    assert parse_results_key(key) == incarnation
    assert parse_results_key(zenoh.KeyExpr(key)) == incarnation
    assert k.incarnation_of(key) == incarnation
    assert run_id_of_key(key) == run_id


@pytest.mark.parametrize(
    "key",
    [
        "dfd/run/results/007",
        "dfd/run/results/+7",
        "dfd/run/results/-7",
        "dfd/run/results/",
        "dfd/run/results/*",
        "dfd/run/results/7/8/9",
        "dfd/run/results/7/bad worker",
        "dfd/run/results/7.0",
        "dfd/run/results/0x10",
        f"dfd/run/results/{2**63}",
        "dfd/run/result/7",
        "dfd/run/results",
        "xyz/run/results/7",
        "dfd/r*n/results/7",
        "dfd/run/results/７",  # a fullwidth digit
        "",
    ],
)
def test_malformed_results_keys_rejected(key: str) -> None:
    with pytest.raises(ProtocolError):
        parse_results_key(key)


def test_incarnation_of_requires_this_run() -> None:
    with pytest.raises(ProtocolError, match="not for run"):
        Keys("a").incarnation_of(Keys("b").results_for(1))


@pytest.mark.parametrize("incarnation", [-1, 2**63, True, 1.0, "1"])
def test_results_for_rejects_bad_incarnations(incarnation: object) -> None:
    with pytest.raises(ProtocolError):
        Keys("run").results_for(incarnation)  # type: ignore[arg-type]


@settings(max_examples=500, deadline=None)
@given(st.text(max_size=70) | st.none() | st.integers())
def test_run_id_validation_matches_the_pattern(run_id: object) -> None:
    ok = isinstance(run_id, str) and re.fullmatch(r"[A-Za-z0-9_-]{1,64}", run_id, re.ASCII)
    if ok:
        assert validate_run_id(run_id) == run_id and Keys(run_id).run_id == run_id
    else:
        with pytest.raises(ProtocolError, match="run id"):
            Keys(run_id)  # type: ignore[arg-type]


@pytest.mark.parametrize("worker_id", ["", "a/b", "a*", "$x", "host name", "é", "x" * 129, 5])
def test_bad_worker_ids_rejected(worker_id: object) -> None:
    with pytest.raises(ProtocolError, match="worker id"):
        validate_worker_id(worker_id)
    with pytest.raises(ProtocolError):
        Keys("run").worker(worker_id)  # type: ignore[arg-type]


def test_worker_id_of_liveliness_and_status_keys() -> None:
    k = Keys("run")
    assert k.worker_id_of(k.worker("h-1")) == "h-1"
    assert k.worker_id_of(zenoh.KeyExpr(k.status("h.lan-2"))) == "h.lan-2"
    for key in (Keys("other").worker("h-1"), k.theta, f"{k.root}/workers/a/b"):
        with pytest.raises(ProtocolError):
            k.worker_id_of(key)


def test_run_id_of_key() -> None:
    assert run_id_of_key("dfd/exp_1/config") == "exp_1"
    for key in ("dfd", "dfd/", "other/exp/config", "dfd/a b/config"):
        with pytest.raises(ProtocolError):
            run_id_of_key(key)
