"""The run's final evaluation: the mean evaluation return over the last timesteps of the run;
and the delayed-data study's score, the mean over its last updates (`study_score`).

The paper reports "the average evaluation over the final 1M timesteps" of its 50M-step runs.
Here the span is the final 1M timesteps or the last 5% of the run's timesteps, whichever covers
more (so a 50M-step run averages over its last 2.5M), and a run shorter than the span averages
over all of it. An evaluation belongs to the span by the timesteps at which the θ it evaluated
was made. Fewer than `MIN_EVALS` evaluations in the span make a weak estimate: `too_few` says so
(the mean is still of those there are, None when there are none).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

SPAN_TIMESTEPS = 1_000_000
"""The paper's span: the final 1M timesteps."""
SPAN_FRACTION = 0.05
"""Or this share of the run's timesteps, when that covers more."""
MIN_EVALS = 3
"""Fewer evaluations than this in the span are reported as too few."""
STUDY_SCORE_UPDATES = 50
"""The paper's Fig. 2 score: "the average cumulative reward over the final 50 updates"."""


@dataclass(frozen=True)
class FinalEval:
    mean: float | None
    """Mean of the evaluation returns in the span; None when there are none."""
    count: int
    """Evaluations averaged."""
    from_timesteps: int
    """The span's first timestep (inclusive)."""
    to_timesteps: int
    """The span's last timestep: the run's timesteps."""

    @property
    def too_few(self) -> bool:
        return self.count < MIN_EVALS


def final_span(timesteps: int) -> tuple[int, int]:
    """(first, last) timestep of the final span of a run of `timesteps` timesteps."""
    span = max(SPAN_TIMESTEPS, math.ceil(SPAN_FRACTION * timesteps))
    return max(0, timesteps - span), timesteps


def final_eval(evals: Iterable[tuple[int, float]], timesteps: int) -> FinalEval:
    """The final evaluation of a run of `timesteps` timesteps from its evaluations, each
    (timesteps at which the evaluated θ was made, mean return)."""
    lo, hi = final_span(timesteps)
    returns = [float(r) for ts, r in evals if lo <= ts <= hi]
    mean = math.fsum(returns) / len(returns) if returns else None
    return FinalEval(mean=mean, count=len(returns), from_timesteps=lo, to_timesteps=hi)


def study_score(
    evals: Iterable[tuple[int, float]], updates: int = STUDY_SCORE_UPDATES
) -> tuple[float | None, int]:
    """(mean, count) of the evaluations of the last `updates` evaluated θ, from evaluations
    (update of the evaluated θ, mean return); with --eval-every 1 those are the run's final
    `updates` updates (less any whose episodes were still running at the end). A θ evaluated
    twice (a resumed run) counts once, its latest evaluation. Fewer evaluated θ: all of them;
    none: (None, 0)."""
    by_update: dict[int, float] = {}
    for u, r in evals:
        by_update[int(u)] = float(r)
    last = sorted(by_update)[-updates:] if updates > 0 else []
    if not last:
        return None, 0
    return math.fsum(by_update[u] for u in last) / len(last), len(last)
