"""Per-update diagnostics of a batch: which results it was made of and how they pulled θ.

They answer the questions a batch made mostly of delayed results raises (paper Fig. 2 and its
discussion of systems that collect results faster than they update):

- ``current_fraction``: share of the batch evaluated on θ_u itself;
- ``current_return_mean`` / ``delayed_return_mean`` and ``current_length_mean`` /
  ``delayed_length_mean``: whether the results that come back first (short, failed episodes right
  after an update) and the late ones (long episodes, delayed) differ, i.e. selection by episode
  length;
- ``staleness_return_corr``: Pearson correlation of u − u_i with the reward over the batch;
- ``r_ref`` and ``r_ref_from_current``: where R̃_ref came from (the perturbations of θ_u when they
  are ≥ 20 % of the batch, else the batch mean); ``cohort_reference``: whether this batch compared
  each result with its own θ_{u_i}'s mean instead (``--reference cohort``);
  ``running_reference``: whether it compared every result with the mean of this batch and the
  ones before it (``--reference running``, or ``adaptive`` with more than half of the batch
  delayed); ``epsilon_direction``: whether its delayed results pointed along σε_i alone
  (``--delayed-direction epsilon``, or ``auto`` under the running reference);
  ``running_scale_factor``: this batch's reward standard deviation over the running reference's
  (``--running-scale running``; 1.0 when the batch's own scale was used);
- ``nu_over_sigma_eps``: mean over delayed results of ‖ν_i‖ / (σ √d), how large the offset
  θ_u − θ_{u_i} is next to a perturbation σε (‖ε‖ ≈ √d);
- ``delayed_weight_share``: Σ|w_i| over delayed results ÷ Σ|w_i|, their share of the estimate;
- ``grad_cos_last_step``: cosine between the estimate and the last step θ_u − θ_{u−1}; a mean
  below zero over many updates means the batches keep pulling θ back where it came from;
- ``grad_cos_prev``: cosine between this estimate and the last one (the service keeps it): near 0
  when consecutive batches point nowhere in common, which :func:`split_diagnostics` tells apart
  from a batch that is all noise (``split_half_cos``) and from delayed results that point
  elsewhere than the current ones (``current_delayed_cos``).

Pure functions over numpy arrays; None where a figure is undefined (no delayed result, constant
rewards, the first update).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dfd.learner.batcher import ThetaWindow
from dfd.learner.estimators import Estimate, NoiseSource
from dfd.protocol.records import Result, ResultColumns


def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if x.size else None


def _pearson(x: np.ndarray, y: np.ndarray) -> float:
    """Pearson's r of two non-constant float64 vectors (np.corrcoef's figure, without its
    2×2 covariance matrix: a tenth of the cost at a batch of 20)."""
    dx, dy = x - x.mean(), y - y.mean()
    r = float(dx @ dy / np.sqrt((dx @ dx) * (dy @ dy)))
    return max(-1.0, min(1.0, r))


def batch_diagnostics(
    batch: Sequence[Result],
    est: Estimate,
    window: ThetaWindow,
    update: int,
    sigma: float,
    theta_u: np.ndarray | None = None,
) -> dict[str, float | bool | None]:
    """The diagnostics of one update's batch; `update` is the u the estimate was made at and
    `theta_u` the θ it was made about (default: the window's θ of `update`, as published)."""
    columns = ResultColumns.from_results(batch)  # the batch itself when it is columns
    reward_n = columns.reward_n
    length_n = columns.length_n.astype(np.float64)
    stale_n = update - columns.update_n
    cur = stale_n == 0
    used = cur if est.method != "dfd" else np.ones(len(batch), bool)
    corr = None
    if reward_n.size > 1 and np.ptp(stale_n) > 0 and np.ptp(reward_n) > 0:
        corr = _pearson(stale_n.astype(np.float64), reward_n)
    out: dict[str, float | bool | None] = {
        "batch_return_mean": _mean(reward_n),
        "batch_return_max": float(reward_n.max()) if reward_n.size else None,
        "batch_length_mean": _mean(length_n),
        "delayed_fraction": float(est.delayed_fraction),
        "mean_staleness": float(est.mean_staleness),
        "grad_norm": float(np.linalg.norm(est.grad)),
        "current_fraction": float(cur.mean()) if cur.size else None,
        "current_return_mean": _mean(reward_n[cur]),
        "delayed_return_mean": _mean(reward_n[~cur]),
        "current_length_mean": _mean(length_n[cur]),
        "delayed_length_mean": _mean(length_n[~cur]),
        "staleness_return_corr": corr,
        "r_ref": float(est.r_ref),
        "r_ref_from_current": bool(est.r_ref_from_current),
        "cohort_reference": est.reference == "cohort",
        "running_reference": est.reference == "running",
        "epsilon_direction": est.method == "dfd" and est.direction == "epsilon",
        "centered_rms": float(est.centered_rms),
        "running_scale_factor": float(est.running_scale_factor),
        "nu_over_sigma_eps": None,
        "delayed_weight_share": None,
        "grad_cos_last_step": None,
    }
    if est.method == "dfd" and est.delayed:
        d = est.grad.shape[0]
        ref = (window.get(update) if theta_u is None else theta_u).astype(np.float64)
        # ‖ν‖ once per older θ, then counted by how many delayed results it has
        stale_k, count_k = np.unique(stale_n[~cur], return_counts=True)
        nu_kd = ref - np.stack([window.get(int(update - s)) for s in stale_k.tolist()])
        norm_k = np.sqrt(np.einsum("ij,ij->i", nu_kd, nu_kd))
        out["nu_over_sigma_eps"] = float((norm_k @ count_k) / count_k.sum() / (sigma * np.sqrt(d)))
        w_abs = np.abs(est.weights_n)
        total = float(w_abs.sum())
        if total > 0:
            delayed_used = ~cur[used]
            out["delayed_weight_share"] = float(w_abs[delayed_used].sum() / total)
    if update - 1 in window and update in window:
        step = window.get(update).astype(np.float64) - window.get(update - 1)
        denom = float(np.linalg.norm(step) * np.linalg.norm(est.grad))
        if denom > 0:
            out["grad_cos_last_step"] = float(step @ est.grad / denom)
    return out


def result_contributions(
    est: Estimate,
    update_n: np.ndarray,
    noise: NoiseSource,
    sigma: float,
    theta_u: np.ndarray,
    window: ThetaWindow,
) -> np.ndarray:
    """(used, d) float64: each used result's term c_i of the estimate, grad = Σ_i c_i / used.

    c_i = σ s_i w_i ε_i − w_i ν_{u_i}, the ν term only for the θs whose offset entered the step
    (est.nu_updates); `update_n` is the used results' u_i in the order of est's arrays."""
    d = est.grad.shape[0]
    offsets, coefs, nu_updates, _, _ = est.linear_form(sigma)
    update_n = np.asarray(update_n, dtype=np.int64)
    if update_n.shape != offsets.shape:
        raise ValueError(f"{update_n.size} updates for {offsets.size} used results")
    out = np.empty((offsets.size, d))
    for i, o in enumerate(offsets.tolist()):
        out[i] = coefs[i] * noise.get(int(o), d).astype(np.float64)
    ref = np.asarray(theta_u, dtype=np.float64)
    for u_k in nu_updates.tolist():
        members = update_n == u_k
        nu = ref - window.get(int(u_k)).astype(np.float64)
        out[members] -= est.weights_n[members, None] * nu
    return out


def _cos(a: np.ndarray, b: np.ndarray) -> float | None:
    denom = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(a @ b / denom) if denom > 0 else None


def split_diagnostics(
    batch: Sequence[Result],
    est: Estimate,
    window: ThetaWindow,
    update: int,
    noise: NoiseSource,
    sigma: float,
    theta_u: np.ndarray | None = None,
) -> dict[str, float | None]:
    """How much of a batch's estimate is signal (--split-diagnostics; dfd, fd and es):

    - ``split_half_cos``: cosine between the estimates of two halves of the used results (a
      random split, seeded by the update), each term weighted as in the whole batch. With
      independent results it is ‖s‖² / (‖s‖² + ‖noise of a half‖²): near 0 when the batch is
      all noise, whatever the direction of the last step;
    - ``current_delayed_cos``: cosine between the current results' part and the delayed ones'
      (dfd, both present): whether the delayed results point where the current ones do;
    - ``grad_sq_est`` and ``grad_noise_trace``: with g_A, g_B the two halves' mean terms (h
      results each), g_A · g_B and h ‖g_A − g_B‖² / 2, unbiased for ‖G‖² and tr Σ when the terms
      are independent draws of mean G and covariance Σ. Their ratio, summed over updates before
      dividing, is the gradient noise scale B = tr Σ / ‖G‖² (McCandlish et al. 2018, "An
      Empirical Model of Large-Batch Training"): the batch size past which more results per
      update buy little more progress per update.
    """
    out: dict[str, float | None] = {
        "split_half_cos": None,
        "current_delayed_cos": None,
        "grad_sq_est": None,
        "grad_noise_trace": None,
    }
    if est.method not in ("dfd", "fd", "es") or est.used < 2:
        return out
    columns = ResultColumns.from_results(batch)
    update_n = columns.update_n
    if est.method != "dfd":
        update_n = update_n[update_n == update]
    ref = window.get(update) if theta_u is None else theta_u
    c = result_contributions(est, update_n, noise, sigma, ref, window)
    perm = np.random.default_rng(update).permutation(est.used)
    half = est.used // 2
    a, b = c[perm[:half]].sum(0), c[perm[half : 2 * half]].sum(0)  # an odd one out sits out
    out["split_half_cos"] = _cos(a, b)
    a, b = a / half, b / half
    out["grad_sq_est"] = float(a @ b)
    out["grad_noise_trace"] = float(half * np.square(a - b).sum() / 2)
    cur = update_n == update
    if est.method == "dfd" and cur.any() and not cur.all():
        out["current_delayed_cos"] = _cos(c[cur].sum(0), c[~cur].sum(0))
    return out
