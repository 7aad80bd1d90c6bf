"""--policy auto: the deterministic mlp under --batch-size auto, the paper's gaussian-mlp with a
number, so `--batch-size 40` stays the paper's setup; a policy given by name is used as given."""

from __future__ import annotations

import pytest

from dfd.learner.cli import build_options
from dfd.learner.options import LearnerOptions, OptionError
from dfd.learner.service import Learner, make_run_config

HOPPER = (11, 3, 1000)  # obs dim, action dim, max episode steps


@pytest.mark.parametrize(
    ("kw", "kind"),
    [
        ({}, "mlp"),
        ({"batch_size": 40}, "gaussian-mlp"),
        ({"policy": "gaussian-mlp"}, "gaussian-mlp"),
        ({"policy": "linear", "batch_size": 40}, "linear"),
        ({"policy": "mlp", "batch_size": 40}, "mlp"),
    ],
)
def test_auto_resolves_with_the_batch_size_rule(kw: dict, kind: str) -> None:
    opts = LearnerOptions(env="Hopper-v5", **kw).validate()
    assert opts.resolved_policy == kind
    learner = Learner.create(opts, *HOPPER)
    assert learner.spec.kind == kind
    # the workers build their policy from the run config: the same kind, so the same d
    assert make_run_config(opts, learner.incarnation, "0" * 32).policy_kind == kind


def test_the_paper_setup_keeps_the_papers_policy_and_size() -> None:
    """Hopper-v5's paper policy has d = 5,318 (2A outputs); the deterministic one A outputs."""
    paper = Learner.create(LearnerOptions(env="Hopper-v5", batch_size=40).validate(), *HOPPER)
    auto = Learner.create(LearnerOptions(env="Hopper-v5").validate(), *HOPPER)
    assert paper.spec.num_params == 5318 and paper.spec.out_dim == 6
    assert auto.spec.num_params == 5318 - 64 * 3 - 3 and auto.spec.out_dim == 3


def test_summary_names_the_policy_trained() -> None:
    learner = Learner.create(LearnerOptions(env="Hopper-v5").validate(), *HOPPER)
    assert learner.summary(1.0, "budget")["policy"] == "mlp"


def test_cli_accepts_auto_and_refuses_others() -> None:
    assert build_options({"policy": "auto"}).validate().resolved_policy == "mlp"
    with pytest.raises(OptionError, match="or auto"):
        build_options({"policy": "gaussian"}).validate()
