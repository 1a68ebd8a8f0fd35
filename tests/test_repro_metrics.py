"""The report's metrics on small hand-made records, and the diagnostics' observed runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dsarsa.common.config import RunConfig
from dsarsa.deploy.compose import run_once
from dsarsa.deploy.repro import metrics, running
from dsarsa.master.core import RunRecord


def rec(lengths=(), returns=(), rewards=(), pred=()) -> RunRecord:
    return RunRecord(
        seed=0,
        episode_returns=list(returns),
        episode_lengths=list(lengths),
        step_rewards=list(rewards),
        predicted_delay=list(pred),
    )


# -- settle step ---------------------------------------------------------------------------

# true k = 1: each episode's first k+2 = 3 steps are warm-up. Episodes of 5 and 4 steps:
# global steps 0-4 (warm-up 0-2) and 5-8 (warm-up 5-7).
LENGTHS = [5, 4]
W = 9  # any k in a warm-up step


def test_settle_step_leaves_out_each_episodes_warm_up():
    assert metrics.settle_step([W, W, W, 1, 1, W, W, W, 1], LENGTHS, 1, 9) == 0


def test_settle_step_is_the_step_after_the_last_wrong_choice():
    assert metrics.settle_step([W, W, W, 0, 1, W, W, W, 1], LENGTHS, 1, 9) == 4
    assert metrics.settle_step([W, W, W, 1, 0, W, W, W, 1], LENGTHS, 1, 9) == 5


def test_settle_step_is_none_when_still_wrong_at_the_limit():
    assert metrics.settle_step([W, W, W, 1, 1, W, W, W, 0], LENGTHS, 1, 9) is None
    assert metrics.settle_step([W, W, W, 0, 1, W, W, W, 1], LENGTHS, 1, 4) is None  # up to step 3 only
    assert metrics.settle_step([W, W, W, 1, 0, W, W, W, 1], LENGTHS, 1, 4) == 0


def test_mean_curve_settle():
    a = rec(pred=[0, 0, 5, 5, 5, 5])
    b = rec(pred=[0, 5, 5, 5, 5, 5])  # means 0, 2.5, 5, 5, 5, 5
    assert metrics.mean_curve_settle([a, b], 1, 6, 5, 0.5) == 2
    assert metrics.mean_curve_settle([a, b], 2, 6, 5, 0.5) == 2  # plotted steps 0, 2, 4
    assert metrics.mean_curve_settle([a, b], 1, 6, 5, 2.5) == 1  # 2.5 off by exactly tol
    c = rec(pred=[5, 5, 5, 5, 5, 4])
    d = rec(pred=[5, 5, 5, 5, 5, 5])  # last mean 4.5: within 0.5, not within 0.4
    assert metrics.mean_curve_settle([c, d], 1, 6, 5, 0.5) == 0
    assert metrics.mean_curve_settle([c, d], 1, 6, 5, 0.4) is None


def test_curve_metrics_of_dsarsa_x_read_the_true_k_from_the_config():
    cfg = RunConfig(world="wmaze", algo="dsarsa-x", delay="1", kmax=2, episodes=2).resolve()
    good = rec(LENGTHS, [-5, -4], pred=[0, 0, 0, 1, 1, 0, 0, 0, 1])  # after warm-up: 1, 1, 1
    late = rec(LENGTHS, [-5, -4], pred=[0, 0, 0, 1, 0, 0, 0, 0, 1])  # 1, 0 (step 4), 1
    m = metrics.curve_metrics(cfg, [good, late])
    assert m["true_k"] == 1
    assert m["true_k_share"]["mean"] == pytest.approx((1 + 2 / 3) / 2)
    assert m["settle_step"]["mean"] == 2.5  # runs settle at 0 and 5
    assert m["settled_in_first_episode"] == 1  # 5 is episode 2's first step
    assert m["settled_in_early_episodes"] == 2  # within 3 episodes
    assert m["settled_within_episode1_runs"] == 1
    assert m["return_all"]["mean"] == -4.5 and m["first_episode_steps"]["mean"] == 5.0


# -- switch steps --------------------------------------------------------------------------


def test_steps_to_switch():
    assert metrics.steps_to_switch([5, 5, 5, 2, 5, 2, 2], 2, 2) == 3
    assert metrics.steps_to_switch([5, 5, 2, 2, 2], 2, 2) == 0
    assert metrics.steps_to_switch([5, 5, 2, 2, 5], 2, 2) is None  # never switched for good
    assert metrics.steps_to_switch([5, 5], 2, 2) is None  # nothing after the change


def test_switch_metrics():
    switched = [
        rec(rewards=[1, 1, 1, 2, 2, 5], pred=[5, 5, 5, 2, 2, 2]),
        rec(rewards=[1, 1, 1, 1, 1, 1], pred=[5, 5, 5, 5, 2, 5]),
    ]
    constant = [rec(rewards=[0, 0, 0, 0, 4, 4], pred=[0, 0, 0, 1, 1, 0])]
    m = metrics.switch_metrics(switched, constant, 3, 1, 2)
    assert (m["switch_at"], m["delay_before"], m["delay_after"]) == (3, 1, 2)
    assert m["steps_to_switch"]["mean"] == 0 and m["steps_to_switch"]["n"] == 1
    assert m["never_switched_runs"] == 1
    assert m["share_new_k_after_switch"]["mean"] == pytest.approx((1 + 1 / 3) / 2)
    assert m["reward_after_switch"]["mean"] == pytest.approx((3 + 1) / 2)
    assert m["constant_share_true_k"]["mean"] == pytest.approx(2 / 3)  # steps 3-5: 1, 1, 0
    assert m["constant_reward"]["mean"] == pytest.approx(8 / 6)


# -- tie share -----------------------------------------------------------------------------


def test_tie_counts():
    choices = [
        (0, 1, 0, {0: 0.5, 1: 0.5}),  # warm-up (step < k+2 = 3): left out
        (0, 3, 1, {0: 0.5, 1: 0.5}),  # the true k chosen: left out
        (0, 3, 0, {0: 0.5, 1: 0.5}),  # wrong, a tie
        (0, 4, 2, {0: 0.1, 1: 0.3, 2: 0.4}),  # wrong, slave 2 strictly higher
        (1, 5, 0, {0: 0.2, 1: 0.2}),  # wrong, a tie, after the early episodes
    ]
    c = metrics.tie_counts(choices, true_k=1, early=1)
    assert (c["all_wrong_choices"], c["all_ties"]) == (3, 2)
    assert c["all_tie_share"] == pytest.approx(2 / 3)
    assert (c["early_wrong_choices"], c["early_ties"], c["early_tie_share"]) == (2, 1, 0.5)
    assert c["early_episodes"] == 1
    assert metrics.tie_counts([], 1, 1)["all_tie_share"] is None


# -- warm-up diagnostic --------------------------------------------------------------------


def test_warmup_excess():
    # k = 5: an episode of 10 steps from a start 3 steps from the goal has 10 - 5 - 3 = 2 extra.
    assert metrics.warmup_excess([10, 12, 7], [3, 4, 2], 5) == [2, 3, 0]
    assert metrics.warmup_excess([10, 12, 7], [3, 4, 2], 5, last=2) == [3, 0]


def test_warmup_summary():
    runs = [rec([5, 13], [-5, -13]), rec([3, 4], [-3, -4])]
    starts = [[2, 1], [2, 2]]
    s = metrics.warmup_summary(runs, starts, k=1, max_start_distance=2)  # long: >= 4 * (1 + 2)
    # excess: 5-1-2, 13-1-1, 3-1-2, 4-1-2 = 2, 11, 0, 1
    assert s["excess_last10_median"] == 1.5 and s["excess_last10_mean"] == 3.5
    assert s["excess_last10_zero_share"] == 0.25
    assert (s["long_at"], s["longest_last10"], s["runs_with_long_last10"]) == (12, 13, 1)
    assert s["return_all"]["mean"] == -6.25 and s["return_last10"]["mean"] == -6.25


def test_stats_sample_sd_and_empty():
    s = metrics.stats([1.0, 3.0, math.nan])
    assert (s["mean"], s["n"], s["min"], s["max"]) == (2.0, 2, 1.0, 3.0)
    assert s["sd"] == pytest.approx(math.sqrt(2))
    assert metrics.stats([]) == {"mean": None, "sd": None, "n": 0}


# -- the diagnostics observe run_once, they do not copy it --------------------------------


@pytest.mark.parametrize(
    "cfg",
    [
        RunConfig(world="wmaze", algo="dsarsa-x", kmax=6, episodes=4, runs=1),
        RunConfig(world="cliff-noisy", algo="dsarsa-x", kmax=6, steps=300, runs=1),
    ],
    ids=["wmaze", "cliff-noisy"],
)
def test_an_observed_run_is_the_plain_run(cfg):
    cfg = cfg.resolve()
    plain = run_once(cfg, 1).record
    choices, starts = running.Choices(), running.Starts()
    observed = run_once(cfg, 1, observers=(choices, starts)).record
    assert observed == plain
    assert [k for _, _, k, _ in choices.seen] == plain.predicted_delay
    assert len(starts.states) == len(plain.episode_lengths)
    assert running.tie_share(cfg, 2) == metrics.tie_counts([c for r in range(2) for c in _observed(cfg, r)], 5, 10)


def _observed(cfg: RunConfig, run: int) -> list:
    watch = running.Choices()
    run_once(cfg, run, observers=(watch,))
    return watch.seen


def test_the_warmup_diagnostics_paper_variant_is_the_plain_run():
    cfg = RunConfig(world="wmaze", algo="dsarsa-k", episodes=12, runs=1).resolve()
    d = running.warmup_diagnostic(cfg, 2)
    plain = [run_once(cfg, r).record for r in range(2)]
    assert d["paper"]["return_all"] == metrics.stats([np.mean(r.episode_returns) for r in plain])
    assert d["paper"]["longest_last10"] == max(max(r.episode_lengths[-10:]) for r in plain)
    assert d["greedy_bootstrap"]["return_all"]["n"] == 2
