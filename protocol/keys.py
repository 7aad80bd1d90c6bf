"""Every Zenoh key expression dfd uses, all under ``dfd/<run-id>/`` (paper §3.2's two channels).

The learner transmits θ_u and u to the workers; each worker transmits R(α), ε, T and u back. Here
those channels, and the few around them, get their names:

=============================  =========================  ======================================
key                            declared by                carries
=============================  =========================  ======================================
``dfd/<run>/theta``            learner (publisher)        θ messages (:mod:`.codec`)
``dfd/<run>/latest_theta``     learner (queryable)        the newest θ message, for late joiners
``dfd/<run>/config``           learner (queryable)        the run config (:mod:`.runconfig`)
``dfd/<run>/learner_status``   learner (queryable)        the learner's progress (:mod:`.status`)
``dfd/<run>/results/<inc>/<w>``  workers (publishers)     result batches (:mod:`.records`) for
                                                          learner incarnation ``<inc>`` from
                                                          worker ``<w>``
``dfd/<run>/relay/<inc>/<s>``  a host's rollout processes  their result batches, to the host's
                                                          relay only (:mod:`.relay`), which sends
                                                          them on as ``results/<inc>/<relay>``
``dfd/<run>/relay_obs/<s>``    a host's rollout processes  their observation deltas, to the host's
                                                          relay only, which merges them into one
                                                          delta on ``obs_stats``
``dfd/<run>/obs_stats``        workers (publishers)       observation deltas (:mod:`.normalizer`)
``dfd/<run>/workers/<id>``     workers (liveliness)       one token per worker process
``dfd/<run>/status/<id>``      workers (publishers)       worker status reports
``dfd/<run>/control``          learner (publisher)        end of run
``dfd/<run>/eval``             reserved                   evaluation records, if published apart
=============================  =========================  ======================================

Results carry the learner incarnation in their key so a learner pairs a result with its own θ only
(never with the θ of a crashed predecessor whose update numbers coincide). Workers that do not know
the run id query :data:`DISCOVER_CONFIG`; ``dfd-learner status`` asks
:data:`DISCOVER_LEARNER_STATUS` and listens on :data:`DISCOVER_WORKER_STATUS`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

from dfd.protocol.errors import INT64_MAX, ProtocolError

__all__ = [
    "DISCOVER_CONFIG",
    "DISCOVER_LEARNER_STATUS",
    "DISCOVER_WORKER_STATUS",
    "PREFIX",
    "RELAY_ALL",
    "RELAY_OBS_ALL",
    "RUN_ID_PATTERN",
    "WORKER_ID_PATTERN",
    "Keys",
    "parse_relay_key",
    "parse_relay_obs_key",
    "parse_results_key",
    "parse_results_key_worker",
    "run_id_of_key",
    "validate_run_id",
    "validate_worker_id",
]

PREFIX = "dfd"
RUN_ID_PATTERN = r"[A-Za-z0-9_-]{1,64}"
WORKER_ID_PATTERN = r"[A-Za-z0-9_.-]{1,128}"
"""Worker ids such as ``<hostname>-<pid>``; dots are allowed for fully qualified host names."""
DISCOVER_CONFIG = f"{PREFIX}/*/config"
"""Query this to find the runs whose learners are reachable."""
DISCOVER_LEARNER_STATUS = f"{PREFIX}/*/learner_status"
"""Query this for the progress of every reachable learner."""
DISCOVER_WORKER_STATUS = f"{PREFIX}/*/status/*"
"""Subscribe to this for the status reports of every run's workers."""

_RUN_ID = re.compile(RUN_ID_PATTERN)
_WORKER_ID = re.compile(WORKER_ID_PATTERN)
_INCARNATION = re.compile(r"0|[1-9][0-9]{0,18}")  # canonical decimal, one spelling per value
_RESULTS_KEY = re.compile(rf"{PREFIX}/({RUN_ID_PATTERN})/results/([^/]*)(?:/([^/]*))?")
_RELAY_KEY = re.compile(rf"{PREFIX}/({RUN_ID_PATTERN})/relay/([^/]*)/([0-9]{{1,5}})")
RELAY_ALL = f"{PREFIX}/*/relay/*/*"
"""Subscribe to this for every run's relayed batches (a host relay does, on its own router)."""
_RELAY_OBS_KEY = re.compile(rf"{PREFIX}/({RUN_ID_PATTERN})/relay_obs/([0-9]{{1,5}})")
RELAY_OBS_ALL = f"{PREFIX}/*/relay_obs/*"
"""Subscribe to this for every run's relayed observation deltas (a host relay does)."""
_RUN_KEY = re.compile(rf"{PREFIX}/({RUN_ID_PATTERN})(?:/.*)?")


def validate_run_id(run_id: Any) -> str:
    """``run_id`` if it is 1 to 64 characters of ``[A-Za-z0-9_-]``."""
    if not isinstance(run_id, str) or not _RUN_ID.fullmatch(run_id):
        raise ProtocolError(
            f"run id must be 1 to 64 characters of letters, digits, '_' or '-', got {run_id!r}"
        )
    return run_id


def validate_worker_id(worker_id: Any) -> str:
    """``worker_id`` if it is 1 to 128 characters of ``[A-Za-z0-9_.-]``."""
    if not isinstance(worker_id, str) or not _WORKER_ID.fullmatch(worker_id):
        raise ProtocolError(
            "worker id must be 1 to 128 characters of letters, digits, '_', '.' or '-', "
            f"got {worker_id!r}"
        )
    return worker_id


def _parse_incarnation(text: str, key: str) -> int:
    if not _INCARNATION.fullmatch(text) or int(text) > INT64_MAX:
        raise ProtocolError(
            f"results key {key!r}: the incarnation must be a decimal integer in [0, 2**63 - 1] "
            "without sign or leading zeros"
        )
    return int(text)


def parse_results_key(key: Any) -> int:
    """The learner incarnation in ``dfd/<run>/results/<inc>[/<worker>]`` (str or KeyExpr)."""
    return parse_results_key_worker(key)[0]


def parse_results_key_worker(key: Any) -> tuple[int, str | None]:
    """(incarnation, worker id or None) of ``dfd/<run>/results/<inc>[/<worker>]``."""
    key = str(key)
    m = _RESULTS_KEY.fullmatch(key)
    if m is None:
        raise ProtocolError(
            f"not a results key (dfd/<run>/results/<incarnation>[/<worker>]): {key!r}"
        )
    worker = m.group(3)
    return _parse_incarnation(m.group(2), key), (
        None if worker is None else validate_worker_id(worker)
    )


def parse_relay_key(key: Any) -> tuple[str, int, int]:
    """(run id, incarnation, slot) of a host-local ``dfd/<run>/relay/<inc>/<slot>`` key."""
    text = str(key)
    m = _RELAY_KEY.fullmatch(text)
    if m is None or int(m.group(3)) > 2**16 - 1:
        raise ProtocolError(f"not a relay key (dfd/<run>/relay/<incarnation>/<slot>): {key!r}")
    return m.group(1), _parse_incarnation(m.group(2), text), int(m.group(3))


def parse_relay_obs_key(key: Any) -> tuple[str, int]:
    """(run id, slot) of a host-local ``dfd/<run>/relay_obs/<slot>`` key."""
    m = _RELAY_OBS_KEY.fullmatch(str(key))
    if m is None or int(m.group(2)) > 2**16 - 1:
        raise ProtocolError(f"not a relay observation key (dfd/<run>/relay_obs/<slot>): {key!r}")
    return m.group(1), int(m.group(2))


def run_id_of_key(key: Any) -> str:
    """The run id of any dfd key, e.g. of a reply to :data:`DISCOVER_CONFIG`."""
    key = str(key)
    m = _RUN_KEY.fullmatch(key)
    if m is None:
        raise ProtocolError(f"not a dfd key (dfd/<run-id>/...): {key!r}")
    return m.group(1)


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    run_id: str

    def __post_init__(self) -> None:
        validate_run_id(self.run_id)

    @property
    def root(self) -> str:
        return f"{PREFIX}/{self.run_id}"

    @property
    def theta(self) -> str:
        """θ broadcasts (learner publishes)."""
        return f"{self.root}/theta"

    @property
    def latest_theta(self) -> str:
        """The newest θ message (learner's queryable), for workers that join late."""
        return f"{self.root}/latest_theta"

    @property
    def config(self) -> str:
        """The run config (learner's queryable)."""
        return f"{self.root}/config"

    @property
    def learner_status(self) -> str:
        """The learner's progress (learner's queryable): update, timesteps, rate, last eval."""
        return f"{self.root}/learner_status"

    @property
    def results(self) -> str:
        """Prefix of the result keys; workers put on :meth:`results_for`."""
        return f"{self.root}/results"

    @property
    def results_all(self) -> str:
        """Every incarnation's results, from every worker: what a learner subscribes to."""
        return f"{self.results}/**"

    def results_for(self, incarnation: int, worker_id: str | None = None) -> str:
        """Where results for learner ``incarnation`` go (``.../<inc>/<worker>`` from a worker,
        so the learner can count each worker's contribution)."""
        if isinstance(incarnation, bool) or not isinstance(incarnation, int):
            raise ProtocolError(f"incarnation must be an int, got {type(incarnation).__name__}")
        if not 0 <= incarnation <= INT64_MAX:
            raise ProtocolError(f"incarnation must be in [0, 2**63 - 1], got {incarnation}")
        if worker_id is not None:
            return f"{self.results}/{incarnation}/{validate_worker_id(worker_id)}"
        return f"{self.results}/{incarnation}"

    def relay_for(self, incarnation: int, slot: int) -> str:
        """Where rollout process `slot` of a host puts its results for learner `incarnation`
        when the host relays them (host-local: no learner subscribes to it)."""
        base = self.results_for(incarnation)  # validates the incarnation
        if isinstance(slot, bool) or not isinstance(slot, int) or not 0 <= slot <= 2**16 - 1:
            raise ProtocolError(f"relay slot must be an int in [0, 65535], got {slot!r}")
        return f"{self.root}/relay/{base.rsplit('/', 1)[1]}/{slot}"

    def relay_obs(self, slot: int) -> str:
        """Where rollout process `slot` of a host puts its observation deltas when the host
        relays them (host-local)."""
        if isinstance(slot, bool) or not isinstance(slot, int) or not 0 <= slot <= 2**16 - 1:
            raise ProtocolError(f"relay slot must be an int in [0, 65535], got {slot!r}")
        return f"{self.root}/relay_obs/{slot}"

    def incarnation_of(self, key: Any) -> int:
        """Like :func:`parse_results_key`, also requiring the key to be this run's."""
        incarnation = parse_results_key(key)
        if run_id_of_key(key) != self.run_id:
            raise ProtocolError(f"results key {str(key)!r} is not for run {self.run_id!r}")
        return incarnation

    @property
    def obs_stats(self) -> str:
        """Observation deltas (workers publish)."""
        return f"{self.root}/obs_stats"

    @property
    def workers(self) -> str:
        """Every worker's liveliness token: what a learner watches."""
        return f"{self.root}/workers/*"

    def worker(self, worker_id: str) -> str:
        """One worker's liveliness token."""
        return f"{self.root}/workers/{validate_worker_id(worker_id)}"

    @property
    def status_all(self) -> str:
        """Every worker's status reports."""
        return f"{self.root}/status/*"

    def status(self, worker_id: str) -> str:
        """One worker's status reports."""
        return f"{self.root}/status/{validate_worker_id(worker_id)}"

    def worker_id_of(self, key: Any) -> str:
        """The worker id in this run's ``workers/<id>`` or ``status/<id>`` key."""
        key = str(key)
        for kind in ("workers", "status"):
            head = f"{self.root}/{kind}/"
            if key.startswith(head):
                return validate_worker_id(key[len(head) :])
        raise ProtocolError(f"not a worker key of run {self.run_id!r}: {key!r}")

    @property
    def control(self) -> str:
        """Run control (learner publishes the end of the run)."""
        return f"{self.root}/control"

    @property
    def eval(self) -> str:
        """Reserved for evaluation records published apart from results."""
        return f"{self.root}/eval"
