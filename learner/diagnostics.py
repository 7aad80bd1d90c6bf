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
  below zero over many updates means the batches keep pulling θ back where it came from.

Pure functions over numpy arrays; None where a figure is undefined (no delayed result, constant
rewards, the first update).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dfd.learner.batcher import ThetaWindow
from dfd.learner.estimators import Estimate
from dfd.protocol.records import Result, ResultColumns


def _mean(x: np.ndarray) -> float | None:
    return float(x.mean()) if x.size else None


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
        corr = float(np.corrcoef(stale_n.astype(np.float64), reward_n)[0, 1])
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
        norms = {}
        for u_i in np.unique(update - stale_n[~cur]).tolist():
            norms[u_i] = float(np.linalg.norm(ref - window.get(int(u_i))))
        nu_n = np.array([norms[update - s] for s in stale_n[~cur].tolist()])
        out["nu_over_sigma_eps"] = float(nu_n.mean() / (sigma * np.sqrt(d)))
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
