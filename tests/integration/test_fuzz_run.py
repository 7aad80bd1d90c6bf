"""Fuzzed payloads on the learner's own keys while a real run trains (learner and 2 workers).

A third Zenoh session publishes, with BLOCK congestion control (so nothing is lost in transit),
at least 100,000 payloads on the keys the learner subscribes to: random bytes and mutated valid
records on `results/<incarnation>/<worker>` with the learner's real incarnation (fetched from its
`config` queryable), valid and invalid records on other incarnations, malformed result keys,
malformed observation deltas on `obs_stats` and malformed status reports. Every payload is
classified here first, with the protocol's own decoders, into the one reason the learner must
reject it for; candidates the learner could accept are never sent, so no fuzzed record can change
θ. The test then requires the learner's per-reason counters to equal those predictions exactly,
and the run to learn as a clean one does on any machine (see LEARNED_THRESHOLD).

Paper §3.2 ("DFD Implementation"): a worker transmits R(α), ε, T and u, and the learner pairs
the record with θ_u to form λ_i = σε_i + θ_{u_i} − θ_u. A record that names no θ of this learner
(another incarnation, a future update), no ε of the shared noise table, or an impossible T, or a
payload that is no record at all, must be rejected and counted, never paired.
"""

from __future__ import annotations

import random
import subprocess
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from dfd.protocol.errors import ProtocolError
from dfd.protocol.keys import Keys, parse_results_key_worker
from dfd.protocol.normalizer import RunningStat, decode_obs_delta, encode_obs_delta
from dfd.protocol.policy import PolicySpec
from dfd.protocol.records import (
    Result,
    decode_results,
    encode_result,
    encode_results,
    split_seed,
)
from dfd.protocol.runconfig import RunConfig, decode_run_config
from dfd.protocol.status import WorkerStatus, decode_status, encode_status
from dfd.protocol.zenoh_config import build_config
from tests.integration.helpers import (
    SMALL_NOISE,
    free_port,
    learner_cmd,
    read_metrics,
    read_summary,
    wait_for,
    worker_cmd,
)

RUN_ID = "fuzz"
ENV = "InvertedPendulum-v5"
OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS = 4, 1, 1000
FUTURE_UPDATE = 10**9
"""Updates from here on are in every learner's future in a test run (it makes < 10^4 updates)."""
WAIT_S = 300.0
"""Bound on each wait for an event: only a hang reaches it, however busy the machine is."""
RUN_S = 900.0
"""Bound on the whole run (about 30 s on an idle 2-core machine): only a hang reaches it."""
INT64_MAX = 2**63 - 1

# A clean run of this scenario (the dfd setup of test_training.py, but learner and workers as
# processes) reached 1000 on an idle machine; under two busy loops on 2 cores, 2 of 2 clean runs
# stalled at a median of 80 and 180 within the budget, with a mean staleness of 0.3 against 1.7
# idle. (Why is open: test_training.py's dfd run, threads of one process, reached 1000 under the
# same load at a staleness of 0.35-0.45.) What the fuzz must not take away is that the run
# learns: the bar of test_training.py's fd and es cases, which a clean run meets when loaded too.
LEARNED_THRESHOLD = 40.0
TRAIN_ARGS = (
    "--policy",
    "linear",
    "--sigma",
    "0.1",
    "--batch-size",
    "20",
    "--eval-every",
    "2",
    "--eval-episodes",
    "4",
    "--seed",
    "3",
)


@dataclass
class FuzzPlan:
    """The payloads to send and what the learner must count for them."""

    sends: list[tuple[str, bytes]] = field(default_factory=list)
    expected: Counter[str] = field(default_factory=Counter)
    not_sent: int = 0
    """Candidates the learner could have accepted (e.g. a mutation that made a record valid)."""
    kinds: Counter[str] = field(default_factory=Counter)
    """Payloads sent per generator, for the report."""


class Classifier:
    """What the learner must do with a payload, decided with the protocol's decoders.

    `results(key, payload)` is a Counter of rejection reasons (one per message for key and
    decoding failures, one per record for records that decode), or None if some record could
    be accepted. The record rules are the learner's documented checks, in its order: length
    over the env's limit, a seed outside the noise table, an update in the future.
    """

    def __init__(self, incarnation: int, num_params: int) -> None:
        self.incarnation = incarnation
        self.d = num_params

    def results(self, key: str, payload: bytes) -> Counter[str] | None:
        try:
            incarnation, _worker = parse_results_key_worker(key)
        except ProtocolError:
            return Counter(bad_key=1)
        if incarnation != self.incarnation:
            return Counter(other_incarnation=1)
        try:
            records = decode_results(payload)
        except ProtocolError:
            return Counter(malformed=1)
        out: Counter[str] = Counter()
        for r in records:
            reason = self.record(r)
            if reason is None:
                return None
            out[reason] += 1
        return out

    def record(self, r: Result) -> str | None:
        if r.length > MAX_EPISODE_STEPS:
            return "bad_length"
        if r.seed is not None:
            offset, _sign = split_seed(r.seed)
            if not 0 <= offset <= SMALL_NOISE - self.d:
                return "bad_seed"
        if r.update >= FUTURE_UPDATE:
            return "future_update"
        return None

    @staticmethod
    def obs(payload: bytes) -> Counter[str] | None:
        try:
            decode_obs_delta(payload, OBS_DIM)
        except ProtocolError:
            return Counter(malformed_obs=1)
        return None

    @staticmethod
    def status(payload: bytes) -> Counter[str] | None:
        try:
            decode_status(payload)
        except ProtocolError:
            return Counter(malformed_status=1)
        return None


class Fuzzer:
    """Generates payloads; every generator returns (kind, key, payload)."""

    def __init__(self, rng: random.Random, keys: Keys, incarnation: int, d: int) -> None:
        self.rng = rng
        self.keys = keys
        self.incarnation = incarnation
        self.d = d

    # ------------------------------------------------------------------ pieces
    def _int(self, lo: int, hi: int) -> int:
        """Uniform on a log scale between lo and hi (inclusive), to reach every msgpack width."""
        span = hi - lo
        if span <= 0:
            return lo
        return lo + min(span, self.rng.getrandbits(self.rng.randint(0, span.bit_length())))

    def _reward(self) -> float:
        choice = self.rng.randrange(4)
        if choice == 0:
            return float(self.rng.randint(-1000, 1000))
        if choice == 1:
            return self.rng.gauss(0, 100)
        if choice == 2:
            return float(np.float32(self.rng.gauss(0, 1e6)))
        return self.rng.choice([0.0, -0.0, 1e308, -1e308, 5e-324])

    def _good_seed(self) -> int:
        offset = self.rng.randint(0, SMALL_NOISE - self.d)
        return offset if self.rng.random() < 0.5 else -(offset + 1)

    def _bad_seed(self) -> int:
        offset = self._int(SMALL_NOISE - self.d + 1, INT64_MAX)
        return offset if self.rng.random() < 0.5 or offset == INT64_MAX else -(offset + 1)

    def invalid_record(self) -> Result:
        """A record that decodes but that the learner must reject (bad length, seed or update)."""
        reason = self.rng.randrange(4)
        seed = None if self.rng.random() < 0.2 else self._good_seed()
        length = self.rng.randint(1, MAX_EPISODE_STEPS)
        update = self.rng.randrange(50)
        if reason == 0:
            length = self._int(MAX_EPISODE_STEPS + 1, INT64_MAX)
        elif reason == 1:
            seed = self._bad_seed()
        else:
            update = self._int(FUTURE_UPDATE, INT64_MAX)
        return Result(self._reward(), seed, length, update)

    def valid_record(self) -> Result:
        """A record any learner of this run would take if it came on its incarnation's key."""
        return Result(
            self._reward(),
            None if self.rng.random() < 0.1 else self._good_seed(),
            self.rng.randint(1, MAX_EPISODE_STEPS),
            self.rng.randrange(5),
        )

    def _random_bytes(self, max_len: int = 96) -> bytes:
        return self.rng.randbytes(self.rng.randint(0, max_len))

    def _mutate(self, data: bytes) -> bytes:
        buf = bytearray(data)
        for _ in range(self.rng.randrange(1, 4)):
            op = self.rng.randrange(7)
            if op == 0 and buf:  # flip a bit
                i = self.rng.randrange(len(buf))
                buf[i] ^= 1 << self.rng.randrange(8)
            elif op == 1 and buf:  # replace a byte, often by a msgpack type tag
                i = self.rng.randrange(len(buf))
                tags = [0xC0, 0xC2, 0xC3, 0xCA, 0xCB, 0xCC, 0xCF, 0xD3, 0xD9, 0xDC, 0x90, 0x95]
                buf[i] = (
                    self.rng.choice(tags) if self.rng.random() < 0.5 else self.rng.randrange(256)
                )
            elif op == 2 and buf:  # truncate
                del buf[self.rng.randrange(len(buf)) :]
            elif op == 3:  # append junk
                buf += self.rng.randbytes(self.rng.randrange(1, 9))
            elif op == 4 and buf:  # insert a byte
                i = self.rng.randrange(len(buf) + 1)
                buf[i:i] = self.rng.randbytes(1)
            elif op == 5 and len(buf) > 1:  # delete a byte
                del buf[self.rng.randrange(len(buf))]
            elif op == 6 and buf:  # duplicate a slice
                i = self.rng.randrange(len(buf))
                j = self.rng.randrange(i, len(buf) + 1)
                buf[j:j] = buf[i:j]
        return bytes(buf)

    def _bad_record_obj(self) -> object:
        """A Python object shaped almost like a record, with one field of the wrong kind."""
        bad_values = [
            [True, 7, 10, 2],
            ["1.5", 7, 10, 2],
            [float("nan"), 7, 10, 2],
            [float("inf"), 7, 10, 2],
            [1.5, 7.0, 10, 2],
            [1.5, 2**63, 10, 2],
            [1.5, 2**64 - 1, 10, 2],
            [1.5, 7, 10, 2**64 - 1],
            [1.5, 7, 2**63, 2],
            [1.5, 7, 0, 2],
            [1.5, 7, -1, 2],
            [1.5, 7, 10, -1],
            [1.5, 7, 10.0, 2],
            [1.5, 7, True, 2],
            [1.5, 7, 10, None],
            [1.5, b"\x00" * 4, 10, 2],
            [1.5, 7, 10],
            [1.5, 7, 10, 2, 0],
            [],
            {"reward": 1.5},
            [1.5],
        ]
        return bad_values[self.rng.randrange(len(bad_values))]

    def _worker_key(self) -> str:
        if self.rng.random() < 0.1:
            return self.keys.results_for(self.incarnation)
        return self.keys.results_for(self.incarnation, f"fuzz-{self.rng.randrange(8)}")

    # ------------------------------------------------------------------ generators
    def results_random(self) -> tuple[str, str, bytes]:
        if self.rng.random() < 0.001:
            payload = self.rng.randbytes(self.rng.randrange(256 * 1024 + 1, 300_000))
        else:
            payload = self._random_bytes()
        return "results_random", self._worker_key(), payload

    def results_mutated(self) -> tuple[str, str, bytes]:
        n = self.rng.randrange(1, 9)
        payload = encode_results([self.invalid_record() for _ in range(n)])
        return "results_mutated", self._worker_key(), self._mutate(payload)

    def results_invalid(self) -> tuple[str, str, bytes]:
        n = self.rng.randrange(1, 17)
        records = [self.invalid_record() for _ in range(n)]
        payload = encode_results(records) if n > 1 or self.rng.random() < 0.5 else None
        if payload is None:  # a bare record, which decode_results also accepts
            payload = encode_result(records[0])
        return "results_invalid", self._worker_key(), payload

    def results_bad_shape(self) -> tuple[str, str, bytes]:
        objs = [self._bad_record_obj() for _ in range(self.rng.randrange(1, 4))]
        obj = objs[0] if self.rng.random() < 0.3 else objs
        return "results_bad_shape", self._worker_key(), msgpack.packb(obj)

    def other_incarnation(self) -> tuple[str, str, bytes]:
        inc = self.rng.randrange(2**63)
        if inc == self.incarnation:
            inc ^= 1
        if self.rng.random() < 0.1:
            inc = 0 if self.incarnation else 1
        worker = None if self.rng.random() < 0.2 else f"fuzz-{self.rng.randrange(8)}"
        # valid records too: only the key says they are not for this learner's θ
        if self.rng.random() < 0.7:
            payload = encode_results([self.valid_record() for _ in range(self.rng.randrange(1, 9))])
        else:
            payload = self._random_bytes()
        return "other_incarnation", self.keys.results_for(inc, worker), payload

    def bad_key(self) -> tuple[str, str, bytes]:
        inc = str(self.incarnation)
        forms = [
            f"0{inc}/fuzz-0",
            f"+{inc}/fuzz-0",
            f"-{inc}",
            f"{inc}x/fuzz-0",
            "abc",
            str(2**63),
            f"{2**64 + self.incarnation}/fuzz-0",
            f"{inc}/fuzz-0/extra",
            f"{inc}/a/b/c",
            f"{inc}/w+x",
            f"{inc}/w x",
            f"{inc}/{'w' * 129}",
            f"{inc}/é",
            f" {inc}",
            f"{inc}.0",
        ]
        suffix = forms[self.rng.randrange(len(forms))]
        payload = encode_results([self.valid_record()])
        return "bad_key", f"{self.keys.results}/{suffix}", payload

    def obs(self) -> tuple[str, str, bytes]:
        choice = self.rng.randrange(4)
        if choice == 0:
            payload = self._random_bytes(120)
        else:
            dim = OBS_DIM if choice != 3 else self.rng.choice([1, 3, 5, 17])
            count = self.rng.randrange(1, 10**6)
            mean = np.array([self.rng.gauss(0, 1) for _ in range(dim)])
            m2 = np.array([abs(self.rng.gauss(0, 1)) * count for _ in range(dim)])
            good = encode_obs_delta(RunningStat.from_moments(count, mean, m2))
            if choice == 1:
                payload = self._mutate(good)
            elif choice == 2:
                obj = [count, mean.astype("<f8").tobytes(), m2.astype("<f8").tobytes()]
                j = self.rng.randrange(6)
                if j == 0:
                    obj[0] = 0
                elif j == 1:
                    obj[0] = -count
                elif j == 2:
                    obj[2] = (-m2 - 1).astype("<f8").tobytes()
                elif j == 3:
                    obj[1] = np.full(dim, np.nan).astype("<f8").tobytes()
                elif j == 4:
                    obj[0] = float(count)
                else:
                    obj.append(0)
                payload = msgpack.packb(obj, use_bin_type=True)
            else:
                payload = good  # the wrong dimension
        return "obs", self.keys.obs_stats, payload

    def status(self) -> tuple[str, str, bytes]:
        key = self.keys.status(f"fuzz-{self.rng.randrange(8)}")
        if self.rng.random() < 0.4:
            return "status", key, self._random_bytes(120)
        good = encode_status(WorkerStatus(busy=0.5, env_steps=10, rss=2**20, envs=2, episodes=3))
        if self.rng.random() < 0.5:
            return "status", key, self._mutate(good)
        obj = {"busy": 0.5, "env_steps": 10, "rss": 2**20, "envs": 2, "episodes": 3}
        j = self.rng.randrange(5)
        if j == 0:
            obj["busy"] = 1.5
        elif j == 1:
            obj["episodes"] = -1
        elif j == 2:
            del obj["rss"]
        elif j == 3:
            obj["extra"] = 1
        else:
            obj["envs"] = True
        return "status", key, msgpack.packb(obj)


GENERATORS = [
    # generator, share of the payloads
    ("results_random", 0.20),
    ("results_mutated", 0.20),
    ("results_invalid", 0.10),
    ("results_bad_shape", 0.05),
    ("other_incarnation", 0.15),
    ("bad_key", 0.05),
    ("obs", 0.15),
    ("status", 0.10),
]


def plan_fuzz(n: int, keys: Keys, incarnation: int, d: int, seed: int = 0) -> FuzzPlan:
    """`n` payloads, each certain to be rejected, and the per-reason counts they must cause."""
    rng = random.Random(seed)
    fuzzer = Fuzzer(rng, keys, incarnation, d)
    classify = Classifier(incarnation, d)
    generators = [getattr(fuzzer, g) for g, _ in GENERATORS]
    shares = [s for _, s in GENERATORS]
    plan = FuzzPlan()
    while len(plan.sends) < n:
        kind, key, payload = rng.choices(generators, shares)[0]()
        if key.startswith(keys.results):
            verdict = classify.results(key, payload)
        elif key == keys.obs_stats:
            verdict = classify.obs(payload)
        else:
            verdict = classify.status(payload)
        if verdict is None:
            plan.not_sent += 1
            continue
        plan.sends.append((key, payload))
        plan.expected.update(verdict)
        plan.kinds[kind] += 1
    return plan


def _key_class(key: str, incarnation: int) -> str:
    try:
        inc, _worker = parse_results_key_worker(key)
    except ProtocolError:
        return "bad_key"
    return "own" if inc == incarnation else "other"


def rebind(plan: FuzzPlan, placeholder: int, incarnation: int) -> list[tuple[str, bytes]]:
    """The plan's sends with `placeholder` (the incarnation it was made for) replaced by the
    learner's real one; every key keeps its verdict (checked), so `plan.expected` still holds.

    This lets the payloads be made before the run starts. `placeholder` must have 19 digits, so
    no other incarnation in a key can contain it without being it.
    """
    assert len(str(placeholder)) == 19 and placeholder != incarnation
    old, new = str(placeholder), str(incarnation)
    results = Keys(RUN_ID).results
    sends = []
    for key, payload in plan.sends:
        rekeyed = key.replace(old, new)
        if key.startswith(results):
            assert _key_class(rekeyed, incarnation) == _key_class(key, placeholder), key
        sends.append((rekeyed, payload))
    return sends


def fetch_run_config(session: zenoh.Session, keys: Keys, timeout: float = 2.0) -> RunConfig | None:
    for reply in session.get(keys.config, timeout=timeout):
        if reply.ok is not None:
            return decode_run_config(reply.ok.payload.to_bytes())
    return None


def publish_all(session: zenoh.Session, sends: list[tuple[str, bytes]]) -> None:
    block = zenoh.CongestionControl.BLOCK
    pubs: dict[str, zenoh.Publisher] = {}
    try:
        for key, payload in sends:
            pub = pubs.get(key)
            if pub is None:
                if len(pubs) < 256:
                    pub = pubs[key] = session.declare_publisher(key, congestion_control=block)
                else:
                    session.put(key, payload, congestion_control=block)
                    continue
            pub.put(payload)
    finally:
        for pub in pubs.values():
            pub.undeclare()


# ====================================================================== the run


def _learner_cmd(run_dir: Path, port: int, budget: int) -> list[str]:
    return learner_cmd(
        run_dir, listen=f"tcp/127.0.0.1:{port}", budget=budget, run_id=RUN_ID, env=ENV
    )


def _worker_cmd(port: int, seed: int) -> list[str]:
    return worker_cmd(f"tcp/127.0.0.1:{port}", RUN_ID, envs=2, seed=seed)


def run_fuzzed(tmp_path: Path, n_payloads: int, budget: int, seed: int = 0) -> dict:
    """A learner and two workers (processes) train while this process fuzzes the learner.

    Returns the figures the test checks (and bench/fault_matrix.py prints).
    """
    port = free_port()
    run_dir = tmp_path / "run"
    keys = Keys(RUN_ID)
    d = PolicySpec("linear", OBS_DIM, ACT_DIM).num_params
    placeholder = random.Random(seed).randrange(10**18, 2**63)
    plan = plan_fuzz(n_payloads, keys, placeholder, d, seed)
    procs: list[subprocess.Popen] = []
    logs = []
    session = None
    try:
        log = (tmp_path / "learner.log").open("w")
        logs.append(log)
        procs.append(
            subprocess.Popen(
                _learner_cmd(run_dir, port, budget),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        )
        config = build_config(
            mode="client", connect=(f"tcp/127.0.0.1:{port}",), connect_timeout_s=2.0
        )
        session = _open_when_listening(config, procs[0], timeout=WAIT_S)
        cfg = None
        deadline = time.monotonic() + WAIT_S
        while cfg is None and time.monotonic() < deadline:
            cfg = fetch_run_config(session, keys)
        assert cfg is not None, "the learner's config queryable never answered"
        sends = rebind(plan, placeholder, cfg.incarnation)
        # the workers start once the payloads are ready, so the fuzz meets the early updates
        for i in range(2):
            log = (tmp_path / f"worker{i}.log").open("w")
            logs.append(log)
            procs.append(
                subprocess.Popen(
                    _worker_cmd(port, 10 * i),
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                )
            )
        # fuzz a run that is training, not one that is starting
        assert wait_for(lambda: _updates(run_dir) >= 1, timeout=WAIT_S, interval=0.02), "no updates"
        updates_before = _updates(run_dir)
        t0 = time.monotonic()
        publish_all(session, sends)
        # a query answered after the puts on the same link means they all reached the learner
        assert fetch_run_config(session, keys, timeout=WAIT_S) is not None
        fuzz_s = time.monotonic() - t0
        updates_synced = _updates(run_dir)
        session.close()
        session = None
        assert procs[0].wait(timeout=RUN_S) == 0, _tail(tmp_path / "learner.log")
        for p in procs[1:]:
            p.wait(timeout=60)
    finally:
        if session is not None:
            session.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
    summary = read_summary(run_dir)
    return {
        "plan": plan,
        "n_asked": n_payloads,
        "summary": summary,
        "metrics": read_metrics(run_dir),
        "fuzz_s": fuzz_s,
        "updates_before": updates_before,
        "updates_synced": updates_synced,
        "worker_codes": [p.returncode for p in procs[1:]],
    }


def _open_when_listening(config: zenoh.Config, learner: subprocess.Popen, timeout: float):
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if learner.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _updates(run_dir: Path) -> int:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return 0
    rows = [m for m in read_metrics(run_dir) if "timesteps" in m]
    return rows[-1]["update"] if rows else 0


def _tail(path: Path, n: int = 40) -> str:
    return "\n".join(path.read_text().splitlines()[-n:])


# ====================================================================== tests


def test_classifier_agrees_with_a_learner_on_every_kind_of_payload():
    """The predictions are the learner's own verdicts: feed a Learner (no transport) a sample."""
    from dfd.learner.batcher import Verdict
    from dfd.learner.options import LearnerOptions
    from dfd.learner.service import Learner

    opts = LearnerOptions(
        env=ENV, run_id=RUN_ID, policy="linear", noise_size=SMALL_NOISE, batch_size=20
    ).validate()
    learner = Learner.create(opts, OBS_DIM, ACT_DIM, MAX_EPISODE_STEPS)
    keys = Keys(RUN_ID)
    plan = plan_fuzz(5000, keys, learner.incarnation, learner.spec.num_params, seed=1)
    for key, payload in plan.sends:
        if key.startswith(keys.results):
            learner.ingest_results(key, payload)
        elif key == keys.obs_stats:
            learner.ingest_obs(payload)
        else:
            learner.ingest_status(key, payload)
    assert dict(learner.rejected) == dict(plan.expected)
    counts = learner.batcher.counts
    assert counts[Verdict.ACCEPTED] == counts[Verdict.EVALUATION] == 0  # nothing taken in
    assert not learner.results_by_worker and learner.obs_stat.count == 0
    assert not learner.worker_status
    assert set(plan.kinds) == {g for g, _ in GENERATORS}
    assert all(plan.expected[r] > 0 for r in REASONS)


REASONS = (
    "malformed",
    "bad_key",
    "other_incarnation",
    "bad_length",
    "bad_seed",
    "future_update",
    "malformed_obs",
    "malformed_status",
)


def check_fuzzed(out: dict) -> None:
    """The scenario's claims about `out`; raises AssertionError naming the first that fails."""
    plan, summary, metrics = out["plan"], out["summary"], out["metrics"]
    assert len(plan.sends) == out["n_asked"]
    assert summary["completed"] is True, summary
    # the learner kept running after the fuzz reached it, so it drained all of it
    assert summary["updates"] >= out["updates_synced"] + 2, (
        "the run ended before the learner drained the fuzz: raise the budget"
    )
    got = summary["rejected_by_reason"]
    assert "inbox_overflow" not in got
    assert {r: got.get(r, 0) for r in REASONS} == {r: plan.expected[r] for r in REASONS}
    # nothing else was rejected but stale results of the real workers
    assert set(got) - set(REASONS) <= {"too_stale"}
    # no fuzzed record was taken in: only the two real workers contributed
    assert len(summary["results_by_worker"]) == 2
    assert not any(w.startswith("fuzz-") for w in summary["results_by_worker"])
    # and it learned, as a clean run does
    # (the median of the last five evaluations: one evaluation of a policy that has reached 1000
    # can fall to ~30 for a single update, and the last 5% of timesteps may hold only that one)
    evals = [m["eval_return"] for m in metrics if m.get("eval_return") is not None]
    assert summary["final_eval_return"] is not None
    assert float(np.median(evals[-5:])) >= LEARNED_THRESHOLD, evals[-6:]
    assert float(np.median(evals[-5:])) > 2 * evals[0]
    assert out["worker_codes"] == [0, 0]


@pytest.mark.slow
def test_a_fuzzed_run_counts_every_payload_and_still_learns(tmp_path):
    check_fuzzed(run_fuzzed(tmp_path, n_payloads=100_000, budget=400_000))
