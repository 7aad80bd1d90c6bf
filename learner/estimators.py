"""Gradient estimators: delayed finite differences (DFD), finite differences (FD) and ES.

DFD is the paper's eq. (our_gradient_approximator). A result evaluated on
α_i = θ_{u_i} + σ s_i ε_i is read as a perturbation of the current θ_u biased by
ν_i = θ_u − θ_{u_i} (Section 3.1):

    λ_i = σ s_i ε_i − ν_i = σ s_i ε_i + θ_{u_i} − θ_u
    g   = (1/N) Σ_i (R̃_i − R̃_ref) λ_i / ‖λ_i‖²

with s_i ∈ {+1, −1} the sign carried by the signed noise seed. Rewards are standardized per
batch (Algorithm 1; population standard deviation) and R̃_ref, the estimate of R(θ_u) on the
same scale, is the mean standardized reward of the perturbations of θ_u itself when they make up
at least 20% of the batch, otherwise the mean of the whole batch, which is 0 (appendix,
eq. average_calculation). A batch whose rewards are all equal carries no information and gives a
zero gradient.

FD is the same estimator with every result of u_i ≠ u discarded (the paper's FD baseline); the
discarded results' timesteps still count in the budget, so they are reported.

ES is Salimans et al. (2017): antithetic perturbations ±σε (the sign again from the seed),
centered-rank fitness shaping F_i ∈ [−0.5, 0.5] over the batch and g = 1/(σN) Σ_i F_i s_i ε_i, with
results of u_i ≠ u discarded. Tied rewards share their average rank, so equal rewards get equal
fitness; without ties this is exactly OpenAI's centered ranks.

No N×d λ matrix is formed. With ε_i read from the shared noise table, all results of one update
share one ν_k, so ‖λ_i‖² = σ²‖ε_i‖² − 2σ s_i ε_i·ν_k + ‖ν_k‖² and

    g = (σ/N) Σ_i w_i s_i ε_i − (1/N) Σ_k (Σ_{i∈k} w_i) ν_k,     w_i = (R̃_i − R̃_ref) / ‖λ_i‖²

computed over row chunks of ε small enough to stay in a core's L2 cache while the three passes
over them run (ε·ε, ε·ν_k, Σ w_i s_i ε_i). The results are sorted by u_i first, so the chunks
run over the whole batch whatever the number of θs it spans, with one ε·ν_k product per group a
chunk holds, and each ν_k is made once. The passes are float32, the table's own type, through
BLAS, and everything per result (‖λ_i‖², w_i) and the sum over chunks is float64. That halves
the estimate's CPU time against float64 passes at N = 400 (`bench/learner_load.py --cpu`,
docs/performance.md) and agrees with them to ~1e-6 of the estimate's largest component (ES is
the case ν = 0, w_i = F_i/σ²). Every estimate thus has the form g = (1/N) Σ_i w_i λ_i, and the
per-result w_i, ‖λ_i‖² and ⟨λ_i, ν_i⟩ are returned for diagnostics (the paper's Section 4
bias: E⟨λ_i, ν_i⟩ = −‖ν_i‖²).

ARS is Mania, Guy & Recht (2018), Algorithm 2 (V2-t): each direction δ_k = ε_k is evaluated as
an antithetic pair, r+_k = R(θ_u + σε_k) and r−_k = R(θ_u − σε_k); the b directions with the
largest max(r+_k, r−_k) are kept and

    θ_{u+1} = θ_u + α / (b σ_R) Σ_{k ∈ top b} (r+_k − r−_k) ε_k

with σ_R the (population) standard deviation of the 2b rewards kept. `estimate` returns the
ascent direction g = 1/(b σ_R) Σ (r+_k − r−_k) ε_k, and plain SGD (--optimizer auto) supplies
α = --lr. Pairs are matched by their noise offset among the results of θ_u (the first + and the
first − of each offset, in batch order); results of an older θ and halves whose partner is not in
the batch are dropped and counted. Ties in max(r+, r−) keep the direction that completed first,
so exactly b directions enter every step (ARS's reference code keeps every direction at or above
a percentile, which can be more than b on ties). If the 2b rewards are all equal (σ_R = 0) the
step is zero. No division by σ: ARS's step is in units of ε, and σ only sets where the rewards
are measured.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import TYPE_CHECKING, Protocol

import numpy as np

from dfd.protocol.records import Result, ResultColumns, split_seed

if TYPE_CHECKING:
    from dfd.learner.batcher import ThetaWindow

METHODS = ("dfd", "fd", "es", "ars")
REFERENCES = ("paper", "cohort", "adaptive", "running")
"""What R̃_i is compared with: "paper" — R̃_ref, the estimate of R(θ_u) (below); "cohort" — the
mean standardized reward of the batch's results evaluated on the same θ_{u_i}; "adaptive" —
running when more than COHORT_ABOVE_DELAYED of the used results are delayed and their episodes
are not all of one length, else paper; "running" — the mean reward of the results of this batch
and the RUNNING_BATCHES − 1 before it (the `history` the learner passes), one baseline for every
result whatever θ it came from and whichever batch its episode's length put it in."""
RUNNING_BATCHES = 4
"""Batches the running reference averages, this one included: at 64 one-env workers and N = 40,
160 results, ~2.5 rounds of the episodes in flight, so the short episodes of a θ (back first) and
its long ones (back batches later) are measured against the same baseline."""
DIRECTIONS = ("lambda", "epsilon", "auto")
"""dfd's direction for a delayed result: "lambda" — the paper's λ_i = σε_i + θ_{u_i} − θ_u (a
finite difference about θ_u); "epsilon" — σε_i alone, the perturbation as evaluated about its own
θ_{u_i} (a stale gradient, as asynchronous SGD uses one; the reference still decides what R̃_i is
compared with); "auto" — epsilon where the batch's reference is the running one, lambda
elsewhere. A θ's results reach the learner in several batches, sorted by episode length, and the
running baseline is the same for all of them, so over its batches each θ contributes
Σ (R_i − b) σε_i, the estimate of the whole θ; with λ each batch's share would also carry
−ν Σ (R_i − b), which no longer cancels within a batch and grows with the batch's lateness."""
RUNNING_SCALES = ("batch", "running")
"""How the running reference scales R̃_i − b: "batch" — by this batch's standard deviation (as the
paper's reference); "running" — by the standard deviation of the same results the baseline
averages (this batch and the RUNNING_BATCHES − 1 before it), so a θ's results carry one scale
as well as one baseline whichever batch their episode's length put them in (a batch of a θ's
short episodes has a smaller spread than one of its long episodes, and per-batch scaling would
weigh the former's results up)."""
COHORT_SCALES = ("batch", "within")
"""How the cohort reference scales R̃_i − R̃_cohort: "batch" — by the batch's standard deviation,
the same as the paper's reference (between-θ spread included, which the centring then removes,
so the step shrinks as that spread grows); "within" — to unit root mean square over the batch,
i.e. by what the centring leaves, so the weights have the scale of the paper's reference whatever
share of the batch's variance lies between θs."""
COHORT_ABOVE_DELAYED = 0.5
"""Above this share of delayed results (of mixed lengths) "adaptive" uses the running reference.
Results of older θ come back late because their episodes were long, so they score higher than
the current results for a reason unrelated to their ε, and the paper's R̃_ref turns that into a
pull back toward the older θ. Measured on Hopper-v5 (docs/scaling.md, 3 seeds each): with 25 % of
the batch delayed the paper's reference learned best; with most of the batch delayed the cohort
reference beat the paper's, and the running one (with the epsilon direction) beat the cohort's,
which keeps only the spread within (θ, batch) pieces: 43 % of a θ's reward variance at 64
one-env workers, 23 % at 16 × 16 (bench/batch_composition.py)."""

# R(θ_u) is taken from the perturbations of θ_u when they are at least this share of the batch
# (paper appendix, eq. average_calculation); a Fraction so that e.g. 3 of 15 compares exactly.
REF_MIN_FRACTION = Fraction(1, 5)

# float32 elements of ε gathered at once (1 MiB): the chunk and its three passes stay in L2.
CHUNK_ELEMENTS = 1 << 18


_VECDOT = getattr(np, "vecdot", None)  # numpy >= 2.0


def _row_sq(x: np.ndarray) -> np.ndarray:
    """‖x_i‖² of each row: numpy's vecdot (BLAS dots, ~2.5× einsum's speed at d = 5,318) where
    numpy has it (>= 2.0), einsum before."""
    return _VECDOT(x, x) if _VECDOT is not None else np.einsum("ij,ij->i", x, x)


class NoiseSource(Protocol):
    """What the estimators need of the shared noise table (dfd.protocol.noise.NoiseTable)."""

    @property
    def size(self) -> int: ...

    def get(self, offset: int, dim: int) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class Estimate:
    """A gradient estimate for θ_u and what went into it.

    The per-result arrays (`*_n`) follow the order of the used results and satisfy
    grad = (1/used) Σ_i weights_n[i] λ_i.
    """

    method: str
    update: int
    grad: np.ndarray
    """float64 (d,): the ascent direction."""
    used: int
    """Results that entered the estimate."""
    discarded: int
    """Results of u_i ≠ u dropped by fd/es/ars, and ars halves without a partner (their timesteps
    still count in the budget)."""
    delayed: int
    """Used results with u_i < u (dfd only)."""
    delayed_fraction: float
    mean_staleness: float
    """Mean of u − u_i over the used results."""
    max_staleness: int
    r_ref: float
    """R̃_ref on the standardized scale (0.0 for es, whose ranks are centered)."""
    r_ref_from_current: bool
    """Whether R̃_ref came from the perturbations of θ_u (>= 20% of the batch)."""
    reward_mean: float
    """Mean raw reward of the used results."""
    reward_std: float
    """Population standard deviation of the used results' raw rewards."""
    zero_variance: bool
    """All used rewards were equal (or nothing was used): the gradient is zero."""
    timesteps_used: int
    timesteps_discarded: int
    weights_n: np.ndarray
    lambda_sq_n: np.ndarray
    """‖λ_i‖²."""
    lambda_dot_nu_n: np.ndarray
    """⟨λ_i, ν_i⟩ with ν_i = θ_u − θ_{u_i} (0 for perturbations of θ_u)."""
    centered_rms: float = 1.0
    """Root mean square of R̃_i − reference over the used results, on the batch-standardized
    scale, before any cohort rescaling: ≈ 1 for the paper's reference, the within-θ share of the
    batch's spread for the cohort's (0 when all rewards are equal)."""
    running_scale_factor: float = 1.0
    """The batch's standard deviation over the running scale (--running-scale running): what its
    standardized weights were multiplied by; 1.0 where the batch's own scale was used."""
    reference: str = "paper"
    """The reference this batch used (adaptive resolved to paper or running; "ranks" for es,
    "top-b" for ars)."""
    direction: str = "lambda"
    """dfd: the direction its delayed results pointed along (auto resolved: lambda or epsilon)."""
    directions: int = 0
    """ars: the complete antithetic pairs of θ_u in the batch (the best `top_b` enter the step)."""
    unpaired: int = 0
    """ars: results of θ_u whose antithetic partner was not in the batch (dropped; included in
    `discarded`)."""
    offsets_n: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """The used results' noise offsets, in the order of the `*_n` arrays."""
    signs_n: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The used results' signs s_i (±1.0)."""
    nu_updates: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """The older updates u_k whose ν_k = θ_u − θ_{u_k} enters the step, increasing."""
    nu_coefs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Σ_{i of u_k} w_i for each of `nu_updates`: together with the above, the estimate's linear
    form grad = (Σ_i σ s_i w_i ε_i − Σ_k nu_coefs[k] ν_k) / used (:meth:`linear_form`)."""

    def linear_form(
        self, sigma: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """(offsets, coefs, group updates, group coefs, divisor) with grad = (Σ_i coefs[i]
        ε_{offsets[i]} − Σ_k group_coefs[k] ν_k) / divisor, the form an exact replay of the
        update carries (dfd.protocol.replay); an estimate of nothing has divisor 1."""
        coefs = sigma * self.signs_n * self.weights_n
        return self.offsets_n, coefs, self.nu_updates, self.nu_coefs, float(max(1, self.used))

    @property
    def grad_norm(self) -> float:
        return float(np.linalg.norm(self.grad))


def centered_ranks(x_n: np.ndarray) -> np.ndarray:
    """Ranks of x mapped linearly onto [−0.5, 0.5]; ties share their average rank.

    Fewer than two values carry no ordering and get fitness 0.
    """
    x_n = np.asarray(x_n, dtype=np.float64)
    n = x_n.size
    if n < 2:
        return np.zeros(n)
    order = np.argsort(x_n, kind="stable")
    x_sorted = x_n[order]
    new_value = np.empty(n, dtype=bool)
    new_value[0] = True
    np.not_equal(x_sorted[1:], x_sorted[:-1], out=new_value[1:])
    starts = np.flatnonzero(new_value)
    counts = np.diff(np.append(starts, n))
    mean_rank = starts + (counts - 1) / 2.0
    ranks = np.empty(n)
    ranks[order] = mean_rank[np.cumsum(new_value) - 1]
    return ranks / (n - 1) - 0.5


def estimate(
    method: str,
    results: Sequence[Result],
    *,
    theta_u: np.ndarray,
    update: int,
    window: ThetaWindow,
    noise: NoiseSource,
    sigma: float,
    reference: str = "paper",
    reward_shift: float = 0.0,
    top_b: int | None = None,
    direction: str = "auto",
    cohort_scale: str = "batch",
    running_scale: str = "batch",
    history: tuple[float, int] | tuple[float, int, float] = (0.0, 0),
    current_nu: bool = False,
) -> Estimate:
    """Estimate ∇R(θ_u) from a batch of results with the given method (one of METHODS).

    `theta_u` is the float32 θ of `update`, exactly as broadcast; `window` maps every older u_i
    in the batch to its float32 θ (only needed for dfd). Raises ValueError for an evaluation
    record (seed None), a result of a future update, a θ missing from the window, a noise
    offset outside the table, or a non-finite reward.

    `reward_shift` is subtracted from each result's reward once per env step of its episode
    (R − shift × length) before anything else sees the rewards, as ARS does to take a per-step
    alive bonus out of the objective the gradient follows; 0 leaves the rewards as they came.

    `top_b` is ARS's b, the directions kept per step (ars only, where it is required, >= 1).

    `direction` (dfd, one of DIRECTIONS) is what a delayed result points along: the paper's λ_i,
    or its σε_i alone ("epsilon": ν = θ_u − θ_{u_i} is left out of the step and of ‖λ_i‖²), or
    "auto": epsilon when the batch's reference (adaptive resolved) is running, else lambda.

    `cohort_scale` (one of COHORT_SCALES) is how the cohort reference's centred rewards are scaled.

    `current_nu` (dfd, --lookahead): `theta_u` is not the θ the results of `update` were
    evaluated on (the window's θ of `update`, published ahead of it), so they carry a ν too.

    `history` (the running reference) is (sum, count) of the shifted rewards of the results the
    previous RUNNING_BATCHES − 1 updates used, or (sum, count, sum of squares); the baseline is
    their mean with this batch's. `running_scale` (one of RUNNING_SCALES) is what R̃_i − b is
    divided by: "running" needs the sum of squares (the spread of those results with this batch's).
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    if reference not in REFERENCES:
        raise ValueError(f"unknown reference {reference!r}; expected one of {REFERENCES}")
    if direction not in DIRECTIONS:
        raise ValueError(f"unknown direction {direction!r}; expected one of {DIRECTIONS}")
    if cohort_scale not in COHORT_SCALES:
        raise ValueError(f"unknown cohort scale {cohort_scale!r}; expected one of {COHORT_SCALES}")
    if running_scale not in RUNNING_SCALES:
        raise ValueError(
            f"unknown running scale {running_scale!r}; expected one of {RUNNING_SCALES}"
        )
    history_sum, history_count = float(history[0]), int(history[1])
    if history_count < 0 or not np.isfinite(history_sum):
        raise ValueError(f"history must be a finite sum and a count >= 0, got {history}")
    history_sq = float(history[2]) if len(history) > 2 else None
    if history_sq is not None and not (np.isfinite(history_sq) and history_sq >= 0):
        raise ValueError(f"history's sum of squares must be finite and >= 0, got {history}")
    if running_scale == "running" and history_sq is None and history_count > 0:
        raise ValueError("running_scale 'running' needs history as (sum, count, sum of squares)")
    theta_u = np.asarray(theta_u)
    if theta_u.ndim != 1 or theta_u.dtype != np.float32:
        raise ValueError(
            f"theta_u must be a float32 vector, got {theta_u.dtype} of shape {theta_u.shape}"
        )
    d = theta_u.shape[0]
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be finite and > 0, got {sigma}")
    if update < 0:
        raise ValueError(f"update must be >= 0, got {update}")
    if method == "ars" and (
        isinstance(top_b, bool) or not isinstance(top_b, (int, np.integer)) or top_b < 1
    ):
        raise ValueError(f"ars needs top_b, an int >= 1; got {top_b!r}")
    if len(results) == 0:
        raise ValueError("cannot estimate a gradient from an empty batch")

    n_in = len(results)
    if isinstance(results, ResultColumns):
        reward_n, length_n, update_n, offset_n, sign_n = _columns(results, update, d, noise.size)
    else:
        reward_n = np.empty(n_in)
        length_n = np.empty(n_in, dtype=np.int64)
        update_n = np.empty(n_in, dtype=np.int64)
        offset_n = np.empty(n_in, dtype=np.int64)
        sign_n = np.empty(n_in)
        for i, r in enumerate(results):
            if r.seed is None:
                raise ValueError(
                    f"result {i} is an evaluation record (seed None); evaluations never enter a "
                    "gradient"
                )
            if r.update > update:
                raise ValueError(f"result {i} is for update {r.update}, after the current {update}")
            offset, sign = split_seed(r.seed)
            if offset < 0 or offset + d > noise.size:
                raise ValueError(
                    f"result {i}: noise offset {offset} with dim {d} is outside a table of "
                    f"{noise.size} entries"
                )
            reward_n[i] = r.reward
            length_n[i] = r.length
            update_n[i] = r.update
            offset_n[i] = offset
            sign_n[i] = sign
    if not np.all(np.isfinite(reward_n)):
        raise ValueError("rewards must be finite")
    if not np.isfinite(reward_shift):
        raise ValueError(f"reward_shift must be finite, got {reward_shift}")
    if reward_shift != 0.0:
        reward_n = reward_n - reward_shift * length_n
    if method == "ars":
        assert top_b is not None
        return _estimate_ars(
            reward_n, length_n, update_n, offset_n, sign_n, update, d, noise, sigma, int(top_b)
        )

    keep = np.ones(n_in, dtype=bool) if method == "dfd" else update_n == update
    n = int(keep.sum())
    timesteps_used = int(length_n[keep].sum())
    timesteps_discarded = int(length_n[~keep].sum())
    reward_n, update_n, offset_n, sign_n = (
        reward_n[keep],
        update_n[keep],
        offset_n[keep],
        sign_n[keep],
    )
    staleness_n = update - update_n
    current = staleness_n == 0
    n_current = int(current.sum())

    if n == 0:
        empty = np.zeros(0)
        return Estimate(
            method=method,
            update=update,
            grad=np.zeros(d),
            used=0,
            discarded=n_in,
            delayed=0,
            delayed_fraction=0.0,
            mean_staleness=0.0,
            max_staleness=0,
            r_ref=0.0,
            r_ref_from_current=False,
            reward_mean=0.0,
            reward_std=0.0,
            zero_variance=True,
            timesteps_used=0,
            timesteps_discarded=timesteps_discarded,
            weights_n=empty,
            lambda_sq_n=empty,
            lambda_dot_nu_n=empty,
        )

    reward_mean = float(reward_n.mean())
    reward_std = float(reward_n.std())
    zero_variance = bool(np.all(reward_n == reward_n[0]))
    if not np.isfinite(reward_std):
        raise ValueError("reward standard deviation overflows; rewards are too large")

    r_ref = 0.0
    r_ref_from_current = False
    scale: float | None = None  # the running scale, when it replaces the batch's
    if method == "es":
        centered_n = centered_ranks(reward_n)
    elif zero_variance:
        centered_n = np.zeros(n)
    else:
        standardized_n = (reward_n - reward_mean) / reward_std
        if reference == "adaptive":
            # episodes of one length (an env without early ends) come back in start order: no
            # selection by length, so nothing for the cohort reference to remove
            lengths = length_n[keep]
            selected = bool(np.any(lengths != lengths[0]))
            many_delayed = n - n_current > COHORT_ABOVE_DELAYED * n
            reference = "running" if selected and many_delayed else "paper"
        if reference == "running":
            baseline = (history_sum + float(reward_n.sum())) / (history_count + n)
            r_ref = (baseline - reward_mean) / reward_std
            if running_scale == "running":
                sq = (history_sq or 0.0) + float(np.square(reward_n).sum())
                spread = math.sqrt(max(sq / (history_count + n) - baseline * baseline, 0.0))
                # the batch's own scale where the window has no spread (all rewards equal)
                scale = spread if spread > 0 else reward_std
        elif reference == "cohort":
            # each θ_{u_i}'s results centred on their own mean: no contrast between cohorts
            groups, inverse, sizes = np.unique(update_n, return_inverse=True, return_counts=True)
            sums = np.bincount(inverse, weights=standardized_n, minlength=groups.size)
            centered_n = standardized_n - (sums / sizes)[inverse]
        elif Fraction(n_current, n) >= REF_MIN_FRACTION:
            r_ref = float(standardized_n[current].mean())
            r_ref_from_current = True
        if reference != "cohort":
            centered_n = standardized_n - r_ref
    centered_rms = float(np.sqrt(np.mean(np.square(centered_n)))) if method != "es" else 1.0
    if reference == "cohort" and cohort_scale == "within" and centered_rms > 0:
        centered_n = centered_n / centered_rms
    if scale is not None:  # one scale for all of a θ's batches, as one baseline
        centered_n = centered_n * (reward_std / scale)

    if direction == "auto":
        direction = "epsilon" if reference == "running" else "lambda"
    theta_u64 = theta_u.astype(np.float64)
    grad = np.zeros(d)
    weights_n = np.empty(n)
    lambda_sq_n = np.empty(n)
    lambda_dot_nu_n = np.empty(n)
    data = getattr(noise, "data", None)
    table = None
    if isinstance(data, np.ndarray) and data.dtype == np.float32 and data.shape == (noise.size,):
        table = data
    # The used results grouped by u_i (a stable sort): every group's ν_k = θ_u − θ_{u_k} is
    # made once, and the rows are then walked in chunks whatever the groups' sizes, so a batch
    # spread over many θs costs a few calls per chunk, not a pass per θ.
    order = np.argsort(update_n, kind="stable")
    sorted_u = update_n[order]
    first = np.flatnonzero(np.r_[True, sorted_u[1:] != sorted_u[:-1]])
    group_updates = sorted_u[first]
    bounds = np.r_[first, n]
    group_sorted = np.repeat(np.arange(group_updates.size), np.diff(bounds))
    has_nu = np.array(
        [(int(u_k) != update or current_nu) and direction == "lambda" for u_k in group_updates]
    )
    nu_gd = None
    nu_sq_g = np.zeros(group_updates.size)
    if has_nu.any():
        nu_gd = np.zeros((group_updates.size, d))
        for k in np.flatnonzero(has_nu).tolist():
            nu_gd[k] = theta_u64 - _window_theta(window, int(group_updates[k]), d)
        nu_sq_g = np.einsum("ij,ij->i", nu_gd, nu_gd)
        nu32_gd = nu_gd.astype(np.float32)
    rows = max(1, CHUNK_ELEMENTS // d)
    eps_chunk = np.empty((min(rows, n), d), dtype=np.float32)
    for start in range(0, n, rows):
        idx = order[start : start + rows]
        eps = eps_chunk[: idx.size]
        if table is None:
            for j, i in enumerate(idx.tolist()):
                eps[j] = noise.get(int(offset_n[i]), d)
        else:  # the same rows, sliced straight from the table: offsets were checked above
            for j, o in enumerate(offset_n[idx].tolist()):
                eps[j] = table[o : o + d]
        s = sign_n[idx]
        g = group_sorted[start : start + idx.size]
        eps_sq = _row_sq(eps).astype(np.float64)
        eps_nu = np.zeros(idx.size)
        if nu_gd is not None:
            # one matrix-vector product per group the chunk holds (rows of a group are adjacent)
            cuts = np.flatnonzero(np.r_[True, g[1:] != g[:-1], True])
            for a, b in zip(cuts[:-1].tolist(), cuts[1:].tolist(), strict=True):
                k = int(g[a])
                if has_nu[k]:
                    eps_nu[a:b] = eps[a:b] @ nu32_gd[k]
        lam_sq = sigma * sigma * eps_sq - 2.0 * sigma * s * eps_nu + nu_sq_g[g]
        if method == "es":
            w = centered_n[idx] / (sigma * sigma)
        else:
            # λ = 0 only if ν = σsε exactly; it then carries no direction and weighs 0.
            w = np.divide(centered_n[idx], lam_sq, out=np.zeros(idx.size), where=lam_sq > 0)
        grad += (sigma * s * w).astype(np.float32) @ eps
        weights_n[idx] = w
        lambda_sq_n[idx] = lam_sq
        lambda_dot_nu_n[idx] = sigma * s * eps_nu - nu_sq_g[g]
    nu_updates: list[int] = []
    nu_coefs: list[float] = []
    if nu_gd is not None:
        w_sum_g = np.bincount(group_sorted, weights=weights_n[order], minlength=group_updates.size)
        for k in np.flatnonzero(has_nu).tolist():
            grad -= w_sum_g[k] * nu_gd[k]
            nu_updates.append(int(group_updates[k]))
            nu_coefs.append(float(w_sum_g[k]))
    grad /= n

    delayed = n - n_current
    return Estimate(
        method=method,
        update=update,
        grad=grad,
        used=n,
        discarded=n_in - n,
        delayed=delayed,
        delayed_fraction=delayed / n,
        mean_staleness=float(staleness_n.mean()),
        max_staleness=int(staleness_n.max()),
        r_ref=r_ref,
        r_ref_from_current=r_ref_from_current,
        reward_mean=reward_mean,
        reward_std=reward_std,
        zero_variance=zero_variance,
        timesteps_used=timesteps_used,
        timesteps_discarded=timesteps_discarded,
        weights_n=weights_n,
        lambda_sq_n=lambda_sq_n,
        lambda_dot_nu_n=lambda_dot_nu_n,
        centered_rms=centered_rms,
        running_scale_factor=reward_std / scale if scale is not None else 1.0,
        reference="ranks" if method == "es" else reference,
        direction=direction,
        offsets_n=offset_n,
        signs_n=sign_n,
        nu_updates=np.array(nu_updates, dtype=np.int64),
        nu_coefs=np.array(nu_coefs),
    )


def antithetic_pairs(seed_n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The antithetic pairs among signed noise seeds: (plus_k, minus_k), indices into `seed_n`
    of the +ε and −ε halves of each complete pair, in the order the pairs completed (the later
    half's position). Per offset the first + and the first − pair up; repeats and halves without
    a partner are in no pair."""
    seed_n = np.asarray(seed_n, dtype=np.int64)
    plus_n = seed_n >= 0
    offset_n = np.where(plus_n, seed_n, np.invert(seed_n))  # ~s = −s − 1, no overflow
    plus_idx, minus_idx = np.flatnonzero(plus_n), np.flatnonzero(~plus_n)
    plus_off, plus_first = np.unique(offset_n[plus_idx], return_index=True)
    minus_off, minus_first = np.unique(offset_n[minus_idx], return_index=True)
    _, in_plus, in_minus = np.intersect1d(
        plus_off, minus_off, assume_unique=True, return_indices=True
    )
    plus_k = plus_idx[plus_first[in_plus]]
    minus_k = minus_idx[minus_first[in_minus]]
    order = np.argsort(np.maximum(plus_k, minus_k), kind="stable")
    return plus_k[order], minus_k[order]


def ars_select(reward_plus_n: np.ndarray, reward_minus_n: np.ndarray, top_b: int) -> np.ndarray:
    """Indices (ascending) of the `top_b` directions with the largest max(r+, r−); ties keep the
    earlier direction. All of them when there are at most `top_b`."""
    best_n = np.maximum(np.asarray(reward_plus_n, np.float64), np.asarray(reward_minus_n))
    if top_b < 1:
        raise ValueError(f"top_b must be >= 1, got {top_b}")
    order = np.argsort(-best_n, kind="stable")  # stable: equal values stay in index order
    return np.sort(order[:top_b])


def ars_gradient(
    reward_plus_b: np.ndarray, reward_minus_b: np.ndarray, eps_bd: np.ndarray
) -> tuple[np.ndarray, float]:
    """(g, σ_R) of ARS's step over the kept directions: g = 1/(b σ_R) Σ_k (r+_k − r−_k) ε_k with
    σ_R the population std of the 2b rewards; g = 0 when σ_R = 0 (all 2b rewards equal)."""
    reward_plus_b = np.asarray(reward_plus_b, np.float64)
    reward_minus_b = np.asarray(reward_minus_b, np.float64)
    eps_bd = np.asarray(eps_bd)
    b = reward_plus_b.shape[0]
    if reward_minus_b.shape != (b,) or eps_bd.ndim != 2 or eps_bd.shape[0] != b:
        raise ValueError(
            f"ars_gradient needs b rewards of each sign and (b, d) ε; got "
            f"{reward_plus_b.shape}, {reward_minus_b.shape} and {eps_bd.shape}"
        )
    grad = np.zeros(eps_bd.shape[1])
    if b == 0:
        return grad, 0.0
    sigma_r = float(np.concatenate([reward_plus_b, reward_minus_b]).std())
    if not np.isfinite(sigma_r):
        raise ValueError("reward standard deviation overflows; rewards are too large")
    if sigma_r > 0:
        coef_b = (reward_plus_b - reward_minus_b) / (b * sigma_r)
        grad = coef_b @ eps_bd.astype(np.float64)
    return grad, sigma_r


def _estimate_ars(
    reward_n: np.ndarray,
    length_n: np.ndarray,
    update_n: np.ndarray,
    offset_n: np.ndarray,
    sign_n: np.ndarray,
    update: int,
    d: int,
    noise: NoiseSource,
    sigma: float,
    top_b: int,
) -> Estimate:
    """`estimate` for ars, on the checked and shifted columns of a batch."""
    n_in = reward_n.shape[0]
    current_idx = np.flatnonzero(update_n == update)
    seed_c = np.where(
        sign_n[current_idx] > 0, offset_n[current_idx], np.invert(offset_n[current_idx])
    )
    plus_k, minus_k = antithetic_pairs(seed_c)
    directions = plus_k.size
    unpaired = current_idx.size - 2 * directions
    top_k = ars_select(reward_n[current_idx[plus_k]], reward_n[current_idx[minus_k]], top_b)
    plus_i, minus_i = current_idx[plus_k[top_k]], current_idx[minus_k[top_k]]
    eps_bd = np.empty((top_k.size, d), dtype=np.float32)
    for j, o in enumerate(offset_n[plus_i].tolist()):
        eps_bd[j] = noise.get(int(o), d)
    grad, sigma_r = ars_gradient(reward_n[plus_i], reward_n[minus_i], eps_bd)

    used_i = np.sort(np.concatenate([plus_i, minus_i]))
    direction_of = np.empty(n_in, dtype=np.int64)
    direction_of[plus_i] = np.arange(top_k.size)
    direction_of[minus_i] = np.arange(top_k.size)
    n = used_i.size
    reward_used = reward_n[used_i]
    reward_mean = float(reward_used.mean()) if n else 0.0
    # grad = (1/n) Σ_i w_i λ_i with λ_i = σ s_i ε_i and n = 2b: w_i = 2 (r_i − r̄) / (σ σ_R)
    weights_n = np.zeros(n)
    if sigma_r > 0:
        weights_n = 2.0 * (reward_used - reward_mean) / (sigma * sigma_r)
    eps_sq_b = np.einsum("ij,ij->i", eps_bd, eps_bd).astype(np.float64)
    in_pairs = np.zeros(n_in, dtype=bool)
    in_pairs[current_idx[plus_k]] = True
    in_pairs[current_idx[minus_k]] = True
    return Estimate(
        method="ars",
        update=update,
        grad=grad,
        used=n,
        discarded=n_in - 2 * directions,
        delayed=0,
        delayed_fraction=0.0,
        mean_staleness=0.0,
        max_staleness=0,
        r_ref=0.0,
        r_ref_from_current=False,
        reward_mean=reward_mean,
        reward_std=sigma_r,
        zero_variance=not sigma_r > 0,
        timesteps_used=int(length_n[in_pairs].sum()),
        timesteps_discarded=int(length_n[~in_pairs].sum()),
        weights_n=weights_n,
        lambda_sq_n=sigma * sigma * eps_sq_b[direction_of[used_i]],
        lambda_dot_nu_n=np.zeros(n),
        reference="top-b",
        directions=directions,
        unpaired=unpaired,
        offsets_n=offset_n[used_i],
        signs_n=sign_n[used_i],
    )


def _columns(
    results: ResultColumns, update: int, d: int, size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(reward, length, update, offset, sign) of a batch held as columns, checked like the
    per-result loop of `estimate` (same errors, first offending result named)."""
    seed_n = results.seed_n
    offset_n = np.where(seed_n >= 0, seed_n, np.invert(seed_n))  # ~s = −s − 1, no overflow
    bad_n = results.eval_n | (results.update_n > update) | (offset_n < 0) | (offset_n > size - d)
    if bad_n.any():
        i = int(np.flatnonzero(bad_n)[0])
        if results.eval_n[i]:
            raise ValueError(
                f"result {i} is an evaluation record (seed None); evaluations never enter a "
                "gradient"
            )
        if results.update_n[i] > update:
            raise ValueError(
                f"result {i} is for update {results.update_n[i]}, after the current {update}"
            )
        raise ValueError(
            f"result {i}: noise offset {offset_n[i]} with dim {d} is outside a table of "
            f"{size} entries"
        )
    sign_n = np.where(seed_n >= 0, 1.0, -1.0)
    return results.reward_n, results.length_n, results.update_n, offset_n, sign_n


def _window_theta(window: ThetaWindow, update: int, d: int) -> np.ndarray:
    try:
        theta = window.get(update)
    except KeyError:
        raise ValueError(
            f"θ of update {update} is not in the window; results older than the window must be "
            "dropped before estimating"
        ) from None
    if theta.shape != (d,):
        raise ValueError(f"θ of update {update} has shape {theta.shape}, expected ({d},)")
    return theta.astype(np.float64)
