"""Every option of `dfd-learner serve`, in one frozen dataclass.

Each field's docstring (the string literal under it) is also its `--help` text; the CLI reads them
from here so the two never drift. Derived values are properties, never fields rewritten after
parsing. Validation that needs no environment is in `validate()`; `check_env()` also makes the env
once to check its spaces, before any process is spawned.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import os
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dfd.learner.batcher import BEHIND_BATCHES, DEFAULT_MAX_STALENESS, ORDERS, SPLIT_ORDERS
from dfd.learner.estimators import COHORT_SCALES, DIRECTIONS, REFERENCES, RUNNING_SCALES
from dfd.protocol.policy import INIT_SCHEMES

METHODS = ("dfd", "fd", "es", "ars")
OPTIMIZERS = ("adam", "sgd")
THETA_DELTAS = ("sign", "replay")
SIGMA = 0.02
"""σ of the DFD paper (Table 3), the default of dfd, fd and es."""
ARS_SIGMA = 0.025
"""ARS's ν on Hopper (Mania et al. 2018, V2-t), the command line's σ for --method ars."""
ARS_DIRECTIONS = 8
"""ARS's N on Hopper: --batch-size auto is 2 × this (both halves of each pair) for ars."""
ARS_TOP_B = 4
"""ARS's b on Hopper."""
LR_SCALES = ("none", "sqrt")
POLICIES = ("gaussian-mlp", "mlp", "linear")
_RUN_ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


class OptionError(ValueError):
    """An option value a user must fix; the message names the option."""


@dataclass(frozen=True)
class LearnerOptions:
    env: str = "Hopper-v5"
    """Gymnasium env id with Box observation and Box action spaces."""
    method: str = "dfd"
    """Gradient estimator: dfd (reuses delayed results), fd (discards them), es, or ars (ARS
    V2-t: antithetic pairs, top-b directions, plain SGD, a linear policy by default)."""
    seed: int = 0
    """Seed of θ's initialisation and of the learner's random state."""
    total_timesteps: int = 50_000_000
    """Env steps of training results (used or discarded) after which the run ends; eval excluded."""
    batch_size: int | str = "auto"
    """Results per update N (es, ars: N evaluations, N/2 pairs), or auto: N follows the envs in
    flight (ars: 16, ARS's 8 directions on Hopper)."""
    batch_per_env: float = 0.15625
    """With --batch-size auto: N = max(--batch-min, this × the envs in flight workers report)
    (20 up to 128 envs in flight, then 5 results per 32 envs: on a cluster a result is used
    about 6 updates after its θ, which the lookahead carries)."""
    batch_min: int = 20
    """With --batch-size auto: the smallest N (also N until workers have reported)."""
    batch_order: str = "auto"
    """arrival (results in the order they come); newest (arrival order while the learner keeps
    up, the newest N once two batches or more are pending); merge (arrival order while the learner
    keeps up, every pending result, up to 8 N, in one update once two batches or more are
    pending); dfd only, start (each θ's results together, once every worker has moved past it);
    or auto: merge for dfd under --batch-size auto, else arrival (the paper's learner). Two study
    orders (dfd): split-length (of the oldest 2N, the N shortest episodes now, the N longest next
    update) and split-random (the same 2N split at random)."""
    behind_batches: int = BEHIND_BATCHES
    """--batch-order newest or merge (auto's merge included): with this many batches of results
    or more waiting, the learner counts as behind (default 2)."""
    sigma: float = SIGMA
    """Perturbation scale σ: workers evaluate θ + σε (default 0.02; 0.025, ARS's ν, with
    --method ars)."""
    reference: str = "auto"
    """dfd's baseline for R̃_i: paper (R̃_ref), cohort (same-θ_{u_i} mean), running (the mean
    reward of this batch and the 3 before it, the same for every result), adaptive (running for
    a batch mostly of delayed results of mixed lengths, else paper) or auto: adaptive with
    --batch-size auto, paper with a number."""
    reward_shift: float | str = "auto"
    """Subtracted per env step from training rewards (R − shift × length; eval returns unchanged);
    auto: the env's alive bonus (Hopper-v5 1, Humanoid-v5 5) with --batch-size auto or ars,
    else 0."""
    delayed_direction: str = "auto"
    """dfd: what a delayed result's perturbation points along: lambda (the paper's σε_i + θ_{u_i}
    − θ_u), epsilon (σε_i alone, a stale gradient about its own θ_{u_i}) or auto: epsilon in the
    batches that use the running reference, lambda in the others (always, with the paper's)."""
    cohort_scale: str = "batch"
    """dfd/fd, the cohort reference: how a result's reward minus its θ's mean is scaled: batch
    (by the batch's standard deviation, as the paper's reference) or within (to unit root mean
    square over the batch: by the spread within θs, which the centring leaves)."""
    running_scale: str = "batch"
    """dfd/fd, the running reference: what a result's reward minus the running baseline is divided
    by: batch (this batch's standard deviation, as the paper's reference) or running (the spread of
    the results the baseline averages, so all of a θ's batches share one scale too)."""
    lr: float = 0.01
    """Learning rate of the optimizer."""
    lr_warmup: int = 0
    """Updates over which the step grows linearly to full size (update u takes (u + 1) / U of
    it); 0: none, the paper's."""
    lr_scale: str = "none"
    """With --batch-size auto: none (--lr at every N) or sqrt (--lr × √(N / --batch-min))."""
    adam_beta1: float = 0.9
    """Adam's β1, the decay of its first moment (the paper's 0.9; 0 is RMSProp-like, no momentum).
    Asynchronous updates on stale gradients act like extra momentum, which a smaller β1 offsets."""
    lookahead: float | str = "auto"
    """dfd: workers evaluate θ_u + F × (θ_u − θ_{u−1}) (a result is used F updates after its θ,
    on average), the optimizer's θ_u stays the point its λ_i are measured from. F: a number ≥ 0
    (0: off, the paper's), or auto: the mean staleness of the last updates' results with
    --batch-size auto (unless θ travels as replays), else 0. What is published is what is
    evaluated and saved."""
    optimizer: str = "auto"
    """Update rule: adam (β 0.9/0.999, ε 1e-8, gradient ascent), sgd, or auto: sgd (ARS's step
    θ += lr × g) for ars, adam otherwise."""
    ars_top_b: int = ARS_TOP_B
    """ars: directions kept per update, the b with the largest max(r+, r−) (<= --batch-size / 2)."""
    max_staleness: int = DEFAULT_MAX_STALENESS
    """Oldest result used, in updates behind θ_u; older results are dropped and counted."""
    study_delay: int = 0
    """Delayed-data study (the paper's Fig. 2; dfd, a numeric --batch-size): from update K on,
    every batch holds round(P × N) results of θ_{u−K} held back at the learner for K updates,
    the rest of θ_u; results of an older θ are discarded. 0: off."""
    study_delayed_fraction: float = 0.0
    """With --study-delay K: the share P of each batch delayed by exactly K updates, 0 to 1."""
    split_diagnostics: bool = False
    """Per update, also the cosine between the estimates of two random halves of the batch
    (split_half_cos: how much of it is signal) and between its current and delayed results'
    parts (current_delayed_cos); costs a second pass over the batch's noise rows."""
    policy: str = "auto"
    """Policy: gaussian-mlp (the paper's), mlp (deterministic), linear (ARS-style) or auto: mlp
    with --batch-size auto, gaussian-mlp with a number, linear for ars."""
    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes, comma separated (e.g. 64,64); ignored by the linear policy."""
    init: str = "normc"
    """θ_0: normc (unit-norm weight columns, output layer 0.01, zero biases) or uniform."""
    eval_episodes: int = 10
    """Episodes of the unperturbed mean policy per evaluation (0 disables evaluation)."""
    eval_every: int = 5
    """Evaluate θ_u every this many updates (the paper measured every update); with more worker
    processes W than --eval-episodes, every this × ⌈W / --eval-episodes⌉."""
    run_id: str = ""
    """Name of the run in Zenoh keys (dfd/RUN_ID/...); default: the run dir's name."""
    run_dir: Path | None = None
    """Directory for metrics, summary, config and checkpoint; default runs/RUN_ID."""
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Zenoh endpoints to listen on, comma separated (tcp/0.0.0.0:7447 to accept other hosts)."""
    connect: tuple[str, ...] = ()
    """Zenoh endpoints to connect to, e.g. a router's tcp/router:7447."""
    mode: str = "peer"
    """Zenoh session mode: peer (workers connect to the learner) or client (of a router)."""
    multicast: bool = False
    """Enable Zenoh multicast scouting (off: endpoints are explicit)."""
    local_workers: int = 0
    """Worker processes to spawn on this host, connected over loopback."""
    envs_per_worker: int = 0
    """Envs each local worker process steps in lockstep (0: the worker's default)."""
    resume: bool = False
    """Continue the run in --run-dir from its checkpoint (a new run starts if there is none)."""
    zenoh_config: Path | None = None
    """Zenoh JSON5 config file (TLS, auth, access control, ...); the flags above override it."""
    noise_size: int = 2**26
    """Entries (float32) of the shared noise table; one copy per host."""
    noise_seed: int = 123
    """Seed of the shared noise table's contents."""
    checkpoint_every: int = 10
    """Write the checkpoint every this many updates, at most every 2 s (and at exit)."""
    obs_clip: float = 5.0
    """Standardized observations are clipped to ±this."""
    keyframe_every: int = 1
    """θ in full every this many updates, --theta-delta between (1: always; 500 for a thin link)."""
    theta_delta: str = "sign"
    """With --keyframe-every > 1, what goes between keyframes: sign (about a bit per parameter; the
    learner adopts the quantized θ, which trails the optimizer's) or replay (the update's noise
    offsets and weights, ~16 B per result: workers recompute θ_{u+1} bit for bit, so the θ
    evaluated is the optimizer's)."""
    progress: str = "auto"
    """Progress display: auto (a bar when stderr is a terminal, else a log line every 5 s), bar
    or log."""
    tensorboard: Path | None = None
    """Also write each metrics row's numbers as TensorBoard scalars (step: timesteps) to
    DIR/RUN_ID; needs tensorboardX, dfd's tensorboard extra."""
    started_at: float = field(default_factory=time.time, compare=False)
    """Wall-clock start, for the default run id."""

    # ------------------------------------------------------------------ derived values
    @property
    def resolved_run_id(self) -> str:
        if self.run_id:
            return self.run_id
        if self.run_dir is not None:
            return _slug(Path(self.run_dir).resolve().name)
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(self.started_at))
        return _slug(f"{self.env}-{self.method}-s{self.seed}-{stamp}")

    @property
    def resolved_run_dir(self) -> Path:
        if self.run_dir is not None:
            return Path(self.run_dir)
        return Path("runs") / self.resolved_run_id

    @property
    def resolved_tensorboard_dir(self) -> Path | None:
        """Where the run's TensorBoard event files go: DIR/RUN_ID (None without --tensorboard),
        so that one DIR holds many runs side by side and a resumed run finds its own."""
        if self.tensorboard is None:
            return None
        return Path(self.tensorboard) / self.resolved_run_id

    @property
    def study(self) -> bool:
        """Whether this is a delayed-data study run (--study-delay K > 0)."""
        return self.study_delay > 0

    @property
    def batch_auto(self) -> bool:
        """Whether --batch-size is auto."""
        return self.batch_size == "auto"

    @property
    def batch_follows_fleet(self) -> bool:
        """Whether N follows the envs in flight: --batch-size auto, except for ars, whose N
        directions are a hyper-parameter of the method."""
        return self.batch_auto and self.method != "ars"

    @property
    def resolved_optimizer(self) -> str:
        """The update rule: the one given, or for auto sgd (ARS's plain step) for ars and adam
        (the paper's) otherwise."""
        if self.optimizer != "auto":
            return self.optimizer
        return "sgd" if self.method == "ars" else "adam"

    @property
    def resolved_reference(self) -> str:
        """The estimator's reference: auto is adaptive with --batch-size auto, else the paper's."""
        if self.reference != "auto":
            return self.reference
        return "adaptive" if self.batch_auto else "paper"

    @property
    def replaying(self) -> bool:
        """Whether θ travels as exact replays between keyframes (--theta-delta replay)."""
        return self.keyframe_every > 1 and self.theta_delta == "replay"

    @property
    def resolved_batch_order(self) -> str:
        """The batch order the batcher uses: the one given; for auto, merge (a learner that has
        fallen behind catches up in one update instead of letting staleness, and auto lookahead's
        F with it, grow) for dfd under --batch-size auto, else arrival."""
        if self.batch_order != "auto":
            return self.batch_order
        return "merge" if self.batch_auto and self.method == "dfd" else "arrival"

    @property
    def resolved_lookahead(self) -> float | str:
        """F of --lookahead: the number given; for auto, "staleness" (F follows the mean staleness
        of the last updates' results) with --batch-size auto, dfd and no replays, else 0."""
        if self.lookahead != "auto":
            return float(self.lookahead)
        if self.batch_auto and self.method == "dfd" and not self.replaying and not self.study:
            return "staleness"
        return 0.0

    @property
    def resolved_reward_shift(self) -> float:
        """The shift the estimator applies: the number given, or for auto the env's per-step
        alive bonus under --batch-size auto and 0 (the paper's rewards) with a number."""
        if self.reward_shift != "auto":
            return float(self.reward_shift)
        return env_alive_bonus(self.env) if self.batch_auto or self.method == "ars" else 0.0

    @property
    def resolved_policy(self) -> str:
        """The policy kind: the one given, or for auto the deterministic mlp under --batch-size
        auto (training then optimizes the policy that is evaluated, its mean action) and the
        paper's gaussian-mlp with a number."""
        if self.policy != "auto":
            return self.policy
        if self.method == "ars":
            return "linear"
        return "mlp" if self.batch_auto else "gaussian-mlp"

    @property
    def initial_batch_size(self) -> int:
        """N of the first update: the number given, or for auto --batch-min (ars: 2 × ARS's 8
        directions)."""
        if not self.batch_auto:
            return int(self.batch_size)
        return 2 * ARS_DIRECTIONS if self.method == "ars" else self.batch_min

    @property
    def local_connect_endpoint(self) -> str:
        """Where local workers connect: the first TCP listen endpoint, on loopback."""
        for ep in self.listen:
            proto, _, addr = ep.partition("/")
            if proto in ("tcp", "tls") and addr:
                host, _, port = addr.rpartition(":")
                if host in ("0.0.0.0", "[::]", "::", ""):
                    host = "127.0.0.1"
                return f"{proto}/{host}:{port}"
        if self.connect:
            return self.connect[0]
        raise OptionError("--local-workers needs a tcp --listen endpoint (or --connect)")

    def validate(self) -> LearnerOptions:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise OptionError(msg)

        need(
            self.method in METHODS,
            f"--method must be one of {', '.join(METHODS)}, not {self.method!r}",
        )
        need(
            self.optimizer in (*OPTIMIZERS, "auto"),
            f"--optimizer must be adam, sgd or auto, not {self.optimizer!r}",
        )
        need(
            self.policy in (*POLICIES, "auto"),
            f"--policy must be one of {', '.join(POLICIES)} or auto, not {self.policy!r}",
        )
        need(
            self.reference in (*REFERENCES, "auto"),
            f"--reference must be one of {', '.join(REFERENCES)} or auto, not {self.reference!r}",
        )
        need(
            self.init in INIT_SCHEMES,
            f"--init must be one of {', '.join(INIT_SCHEMES)}, not {self.init!r}",
        )
        need(
            self.delayed_direction in DIRECTIONS,
            f"--delayed-direction must be one of {', '.join(DIRECTIONS)}, "
            f"not {self.delayed_direction!r}",
        )
        need(
            self.running_scale in RUNNING_SCALES,
            f"--running-scale must be one of {', '.join(RUNNING_SCALES)}, "
            f"not {self.running_scale!r}",
        )
        need(
            self.cohort_scale in COHORT_SCALES,
            f"--cohort-scale must be one of {', '.join(COHORT_SCALES)}, not {self.cohort_scale!r}",
        )
        need(
            isinstance(self.lr_warmup, int)
            and not isinstance(self.lr_warmup, bool)
            and self.lr_warmup >= 0,
            f"--lr-warmup must be a whole number of updates >= 0, got {self.lr_warmup!r}",
        )
        need(
            self.lr_scale in LR_SCALES,
            f"--lr-scale must be one of {', '.join(LR_SCALES)}, not {self.lr_scale!r}",
        )
        need(
            0.0 <= self.adam_beta1 < 1.0,
            f"--adam-beta1 must be in [0, 1), got {self.adam_beta1}",
        )
        need(
            self.adam_beta1 == 0.9 or self.resolved_optimizer == "adam",
            f"--adam-beta1 is Adam's; the optimizer here is {self.resolved_optimizer}",
        )
        need(
            self.lookahead == "auto" or (_is_real(self.lookahead) and self.lookahead >= 0),
            f"--lookahead must be a number >= 0 or auto, got {self.lookahead!r}",
        )
        need(
            self.lookahead in (0, "auto") or self.method == "dfd",
            f"--lookahead is dfd's (it moves where delayed results are evaluated); "
            f"--method {self.method} uses no delayed result",
        )
        need(
            self.lookahead in (0, "auto") or not self.replaying,
            "--lookahead cannot travel as --theta-delta replay (workers would have to recompute "
            "the extrapolation); use --theta-delta sign or full θ",
        )
        need(self.mode in ("peer", "client"), f"--mode must be peer or client, not {self.mode!r}")
        need(self.progress in ("auto", "bar", "log"), "--progress must be auto, bar or log")
        need(self.sigma > 0 and self.sigma < float("inf"), f"--sigma must be > 0, got {self.sigma}")
        need(
            self.reward_shift == "auto" or _is_real(self.reward_shift),
            f"--reward-shift must be a finite number or auto, got {self.reward_shift!r}",
        )
        need(self.lr > 0 and self.lr < float("inf"), f"--lr must be > 0, got {self.lr}")
        need(
            self.batch_auto
            or (isinstance(self.batch_size, int) and not isinstance(self.batch_size, bool)),
            f"--batch-size must be a number or auto, got {self.batch_size!r}",
        )
        need(
            self.initial_batch_size >= 2,
            f"--batch-size must be at least 2, got {self.batch_size}"
            if not self.batch_auto
            else f"--batch-min must be at least 2, got {self.batch_min}",
        )
        need(
            self.method != "es" or self.initial_batch_size % 2 == 0,
            f"--batch-size must be even for es (antithetic pairs), got {self.initial_batch_size}",
        )
        if self.method == "ars":
            directions = self.initial_batch_size // 2
            need(
                self.initial_batch_size % 2 == 0,
                f"--batch-size must be even for ars (N directions, both halves of each), got "
                f"{self.initial_batch_size}",
            )
            need(
                isinstance(self.ars_top_b, int)
                and not isinstance(self.ars_top_b, bool)
                and 1 <= self.ars_top_b <= directions,
                f"--ars-top-b must be between 1 and the directions per update "
                f"(--batch-size / 2 = {directions}), got {self.ars_top_b}",
            )
        need(
            self.batch_order in ORDERS or self.batch_order == "auto",
            f"--batch-order must be auto or one of {', '.join(ORDERS)}, not {self.batch_order!r}",
        )
        need(
            self.batch_order not in ("start", *SPLIT_ORDERS) or self.method == "dfd",
            f"--batch-order {self.batch_order} needs --method dfd, not {self.method}",
        )
        need(
            self.resolved_batch_order not in ("newest", "merge") or self.method != "ars",
            f"--batch-order {self.batch_order} does not apply to --method ars (its batches are "
            "pairs)",
        )
        need(
            isinstance(self.behind_batches, int)
            and not isinstance(self.behind_batches, bool)
            and self.behind_batches >= 1,
            f"--behind-batches must be a whole number >= 1, got {self.behind_batches}",
        )
        need(
            0 < self.batch_per_env < float("inf"),
            f"--batch-per-env must be > 0, got {self.batch_per_env}",
        )
        need(
            self.total_timesteps >= 1, f"--total-timesteps must be >= 1, got {self.total_timesteps}"
        )
        need(self.max_staleness >= 0, f"--max-staleness must be >= 0, got {self.max_staleness}")
        self._validate_study(need)
        need(self.eval_episodes >= 0, f"--eval-episodes must be >= 0, got {self.eval_episodes}")
        need(self.eval_every >= 1, f"--eval-every must be >= 1, got {self.eval_every}")
        need(self.local_workers >= 0, f"--local-workers must be >= 0, got {self.local_workers}")
        need(
            self.envs_per_worker >= 0, f"--envs-per-worker must be >= 0, got {self.envs_per_worker}"
        )
        need(
            self.checkpoint_every >= 1,
            f"--checkpoint-every must be >= 1, got {self.checkpoint_every}",
        )
        need(
            self.theta_delta in THETA_DELTAS,
            f"--theta-delta must be one of {', '.join(THETA_DELTAS)}, not {self.theta_delta!r}",
        )
        need(self.keyframe_every >= 1, f"--keyframe-every must be >= 1, got {self.keyframe_every}")
        need(self.noise_size >= 1024, f"--noise-size must be >= 1024, got {self.noise_size}")
        need(self.obs_clip > 0, f"--obs-clip must be > 0, got {self.obs_clip}")
        need(all(h >= 1 for h in self.hidden), f"--hidden sizes must be >= 1, got {self.hidden}")
        need(
            bool(self.listen) or bool(self.connect) or self.zenoh_config is not None,
            "give at least one --listen or --connect endpoint (or a --zenoh-config with them)",
        )
        need(
            self.run_id == "" or bool(_RUN_ID_RE.match(self.run_id)),
            f"--run-id must match [A-Za-z0-9_-]{{1,64}}, got {self.run_id!r}",
        )
        if self.zenoh_config is not None:
            need(
                Path(self.zenoh_config).is_file(),
                f"--zenoh-config: no such file {self.zenoh_config}",
            )
        if self.local_workers:
            self.local_connect_endpoint  # noqa: B018 - raises OptionError when impossible
        if self.tensorboard is not None:
            _check_tensorboard(Path(self.tensorboard))
        return self

    def _validate_study(self, need: Callable[[bool, str], None]) -> None:
        """--study-delay and --study-delayed-fraction (the delayed-data study's needs)."""
        k, p = self.study_delay, self.study_delayed_fraction
        need(
            isinstance(k, int) and not isinstance(k, bool) and k >= 0,
            f"--study-delay must be a whole number of updates >= 0 (0: off), got {k!r}",
        )
        need(
            isinstance(p, (int, float)) and not isinstance(p, bool) and 0.0 <= p <= 1.0,
            f"--study-delayed-fraction must be between 0 and 1, got {p!r}",
        )
        if k == 0:
            need(
                p == 0,
                f"--study-delayed-fraction {p} needs --study-delay K (how many updates the "
                "delayed results are held back)",
            )
            return
        need(self.method == "dfd", f"--study-delay needs --method dfd, not {self.method}")
        need(
            not self.batch_auto,
            "--study-delay needs a numeric --batch-size (the study fixes N), not auto",
        )
        need(
            k <= self.max_staleness,
            f"--study-delay {k} must be at most --max-staleness ({self.max_staleness}): "
            "θ of update u − K must still be in the window",
        )
        need(
            self.resolved_batch_order == "arrival",
            f"--study-delay needs --batch-order arrival, not {self.batch_order}",
        )

    def check_env(self) -> tuple[int, int]:
        """Make the env once: it must exist and have Box spaces. Returns (obs_dim, act_dim)."""
        import gymnasium as gym
        import numpy as np

        try:
            env = gym.make(self.env)
        except Exception as exc:  # gymnasium raises several types for unknown or broken ids
            raise OptionError(f"--env {self.env!r}: {exc}") from None
        try:
            obs_space, act_space = env.observation_space, env.action_space
            if not isinstance(act_space, gym.spaces.Box):
                raise OptionError(
                    f"--env {self.env!r} has a {type(act_space).__name__} action space; "
                    "dfd needs a continuous (Box) action space"
                )
            if not isinstance(obs_space, gym.spaces.Box):
                raise OptionError(
                    f"--env {self.env!r} has a {type(obs_space).__name__} observation space; "
                    "dfd needs a Box observation space"
                )
            return int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
        finally:
            env.close()

    def to_toml(self) -> str:
        """The resolved options as TOML (RUN_DIR/config.toml); readable back by --config."""
        lines = []
        for f in dataclasses.fields(self):
            if f.name == "started_at":
                continue
            value = getattr(self, f.name)
            if f.name == "run_id":
                value = self.resolved_run_id
            elif f.name == "run_dir":
                value = str(self.resolved_run_dir)
            if value is None:
                continue
            lines.append(f"{f.name.replace('_', '-')} = {_toml_value(value)}")
        return "\n".join(lines) + "\n"


VIDEO_SUFFIXES = (".mp4", ".gif")


@dataclass(frozen=True)
class PlayOptions:
    """Every option of `dfd-learner play`: run a trained policy and print (or record) episodes."""

    source: Path = Path("runs")
    """A run directory (its checkpoint.npz and config.toml), or a checkpoint file beside its
    config.toml."""
    episodes: int = 3
    """Episodes to run."""
    seed: int = 0
    """Episode i (from 0) starts from env.reset(seed=SEED + i)."""
    max_steps: int = 0
    """End each episode after this many steps (0: at the env's own time limit)."""
    video: Path | None = None
    """Record the episodes to this .mp4 or .gif, rendered offscreen (needs the video extra:
    imageio, imageio-ffmpeg)."""
    fps: float = 0.0
    """Frames per second of the video (0: the env's render_fps); a .gif keeps every k-th
    frame so that it plays at <= 50."""
    width: int = 480
    """Video width in pixels (even for .mp4)."""
    height: int = 480
    """Video height in pixels (even for .mp4)."""

    def validate(self) -> PlayOptions:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise OptionError(msg)

        need(self.episodes >= 1, f"--episodes must be >= 1, got {self.episodes}")
        need(self.max_steps >= 0, f"--max-steps must be >= 0, got {self.max_steps}")
        need(
            0 <= self.fps < float("inf"), f"--fps must be > 0 (or 0 for the env's), got {self.fps}"
        )
        need(
            1 <= self.width <= 8192 and 1 <= self.height <= 8192,
            f"--width and --height must be 1 to 8192 pixels, got {self.width}x{self.height}",
        )
        if self.video is not None:
            video = Path(self.video)
            need(
                video.suffix.lower() in VIDEO_SUFFIXES,
                f"--video must end in .mp4 or .gif, got {str(video)!r}",
            )
            need(
                video.suffix.lower() != ".mp4" or (self.width % 2 == 0 and self.height % 2 == 0),
                f"--width and --height must be even for .mp4 (H.264 4:2:0), "
                f"got {self.width}x{self.height}",
            )
            need(
                video.parent.is_dir(),
                f"--video {video}: no directory {str(video.parent)!r} to write it in",
            )
        return self


def _check_tensorboard(path: Path) -> None:
    """--tensorboard: the writer library is importable, and DIR is (or can be made) a directory."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        raise OptionError(
            "--tensorboard needs the tensorboardX package: pip install 'dfd[tensorboard]' "
            "(in a checkout: pip install '.[tensorboard]')"
        ) from None
    if path.exists() and not path.is_dir():
        raise OptionError(f"--tensorboard {path}: exists and is not a directory")
    existing = next((p for p in (path, *path.resolve().parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise OptionError(f"--tensorboard {path}: {existing} is not a directory")
    if existing is not None and not os.access(existing, os.W_OK | os.X_OK):
        raise OptionError(f"--tensorboard {path}: {existing} is not writable")


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    s = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def _slug(text: str) -> str:
    s = re.sub(r"[^A-Za-z0-9_-]+", "-", text).strip("-")
    return (s or "run")[:64]


def option_help(cls: type = LearnerOptions) -> dict[str, str]:
    """Field name → the docstring under it (used as --help text) for an options dataclass."""
    src = inspect.getsource(cls)
    tree = ast.parse(src)
    cls = tree.body[0]
    assert isinstance(cls, ast.ClassDef)
    out: dict[str, str] = {}
    body = cls.body
    for node, nxt in zip(body, body[1:], strict=False):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(nxt, ast.Expr)
            and isinstance(nxt.value, ast.Constant)
            and isinstance(nxt.value.value, str)
        ):
            out[node.target.id] = " ".join(nxt.value.value.split())
    return out


def parse_count(text: str | int) -> int:
    """Parse a count such as 3000000, 3_000_000, 3e6 or 3M into an int."""
    if isinstance(text, int):
        return text
    s = str(text).strip().replace("_", "").replace(",", "")
    mult = 1
    if s and s[-1] in "kKmMgG":
        mult = {"k": 10**3, "m": 10**6, "g": 10**9}[s[-1].lower()]
        s = s[:-1]
    try:
        value = float(s) * mult
    except ValueError:
        raise OptionError(f"not a count: {text!r} (use e.g. 3000000, 3_000_000 or 3e6)") from None
    if value != value or value in (float("inf"), float("-inf")) or value != int(value):
        raise OptionError(f"not a whole count: {text!r}")
    return int(value)


def default_sigma(method: str) -> float:
    """σ when none is given: ARS's ν for ars, the DFD paper's σ otherwise."""
    return ARS_SIGMA if method == "ars" else SIGMA


def _number_or_auto(text: str | float, error: str) -> float | str:
    """ "auto" or a number, from a flag, a DFD_* variable or TOML; `error` names the flag."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        return float(text)
    s = str(text).strip().lower()
    if s == "auto":
        return "auto"
    try:
        return float(s)
    except ValueError:
        raise OptionError(f"{error}, got {text!r}") from None


def parse_lookahead(text: str | float) -> float | str:
    """--lookahead: "auto" or a number >= 0."""
    return _number_or_auto(text, "--lookahead must be a number >= 0 or auto")


def parse_reward_shift(text: str | float) -> float | str:
    """--reward-shift: "auto" or a number."""
    return _number_or_auto(text, "--reward-shift must be a number or auto")


def _is_real(x: object) -> bool:
    """A finite int or float (not a bool, not a string such as "auto")."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and abs(x) < float("inf")


@functools.cache
def env_alive_bonus(env_id: str) -> float:
    """The reward a gymnasium env pays per step for staying alive: the MuJoCo locomotion envs'
    ``healthy_reward`` (Hopper-, Walker2d-, Ant-v5 1.0, Humanoid-v5 5.0); 0 for envs without one
    (HalfCheetah, Swimmer, InvertedPendulum, anything unknown).

    With early termination that bonus makes return grow with episode length, so a policy that
    stands still scores ~1000 on Hopper-v5 and the first improvements are all "survive longer";
    ARS (Mania et al. 2018) subtracts it during training (its `shift`) for the same reason.
    """
    import gymnasium as gym

    try:
        env = gym.make(env_id)
    except Exception:  # an unknown id is reported by check_env; nothing to shift here
        return 0.0
    try:
        bonus = getattr(env.unwrapped, "_healthy_reward", None)
        if isinstance(bonus, (int, float)) and not isinstance(bonus, bool) and bonus == bonus:
            return float(bonus)
        return 0.0
    finally:
        env.close()


def parse_batch_size(text: str | int) -> int | str:
    """--batch-size: "auto" or a whole number."""
    if isinstance(text, int) and not isinstance(text, bool):
        return text
    s = str(text).strip().lower()
    if s == "auto":
        return "auto"
    try:
        return int(s)
    except ValueError:
        raise OptionError(f"--batch-size must be a number or auto, got {text!r}") from None


def parse_int_list(text: str | tuple[int, ...] | list[int]) -> tuple[int, ...]:
    if isinstance(text, (tuple, list)):
        return tuple(int(v) for v in text)
    s = str(text).strip()
    if s in ("", "none"):
        return ()
    try:
        return tuple(int(v) for v in s.split(",") if v.strip())
    except ValueError:
        raise OptionError(f"--hidden must be comma-separated integers, got {text!r}") from None


def parse_endpoints(text: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    if isinstance(text, (tuple, list)):
        return tuple(str(v) for v in text)
    return tuple(v.strip() for v in str(text).split(",") if v.strip())


@dataclass(frozen=True)
class StatusOptions:
    """Every option of `dfd-learner status` (a read-only view of the runs a Zenoh node reaches)."""

    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    """Zenoh endpoint(s) of a learner or router, comma separated (e.g. tcp/HOST:7447)."""
    run: str = ""
    """Show only this run id (default: every run that answers)."""
    watch: bool = False
    """Refresh every --every-s seconds until Ctrl-C."""
    every_s: float = 2.0
    """With --watch: seconds between refreshes."""
    window_s: float = 5.0
    """Seconds of worker status reports to listen to (workers report every 2 s; env steps/s needs
    two reports). Without --watch, it ends sooner once every worker has reported twice."""
    timeout_s: float = 5.0
    """Seconds to wait for the connection and for the learners' answers."""
    mode: str = "client"
    """Zenoh session mode: client (of the learner or a router) or peer."""
    zenoh_config: Path | None = None
    """Zenoh JSON5 config file (TLS, auth, ...); the flags above override it."""

    def validate(self) -> StatusOptions:
        from dfd.protocol.errors import ProtocolError
        from dfd.protocol.keys import validate_run_id
        from dfd.protocol.zenoh_config import validate_endpoint

        if not self.connect:
            raise OptionError("--connect needs at least one endpoint, e.g. tcp/HOST:7447")
        for ep in self.connect:
            try:
                validate_endpoint(ep)
            except ValueError as exc:
                raise OptionError(f"--connect: {exc}") from None
        if self.run:
            try:
                validate_run_id(self.run)
            except ProtocolError as exc:
                raise OptionError(f"--run: {exc}") from None
        for name in ("every_s", "window_s", "timeout_s"):
            value = getattr(self, name)
            if not (value > 0 and value < float("inf")):
                raise OptionError(f"--{name.replace('_', '-')} must be > 0, got {value}")
        if self.mode not in ("client", "peer"):
            raise OptionError(f"--mode must be client or peer, not {self.mode!r}")
        if self.zenoh_config is not None and not Path(self.zenoh_config).is_file():
            raise OptionError(f"--zenoh-config: no such file {self.zenoh_config}")
        return self
