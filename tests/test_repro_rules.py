"""The report's verdict rules at their boundaries, on hand-made stat dicts."""

from __future__ import annotations

import math

import pytest

from dsarsa.deploy.repro import rules


def st(mean: float | None, sd: float = 0.0, n: int = 10) -> dict:
    return {"mean": mean, "sd": sd, "n": n}


# -- as good as: mean(A) >= mean(B) - max(2 se, 10% |mean(B)|) ------------------------------


def test_as_good_at_the_relative_tolerance():
    b = st(-100.0)  # sd 0: the tolerance is 10% of |-100| = 10
    assert rules.tolerance(st(-110.0), b) == 10.0
    assert rules.as_good(st(-110.0), b)  # on the boundary: inside
    assert not rules.as_good(st(-110.01), b)


def test_as_good_at_twice_the_standard_error_of_the_difference():
    # sd 2 over 4 runs: se 1 each, se of the difference √2, tolerance 2√2 ≈ 2.83 > 10% of 1.
    b = st(1.0, sd=2.0, n=4)
    assert rules.tolerance(st(0.0, sd=2.0, n=4), b) == pytest.approx(2 * math.sqrt(2))
    assert rules.as_good(st(1.0 - 2.82, sd=2.0, n=4), b)
    assert not rules.as_good(st(1.0 - 2.83, sd=2.0, n=4), b)


def test_one_run_has_no_standard_error():
    assert rules.tolerance(st(0.0, sd=5.0, n=1), st(20.0, sd=5.0, n=1)) == 2.0


def test_compare_names_same_better_worse():
    assert rules.compare(st(-105.0), st(-100.0)) == "the same within the rule"
    assert rules.compare(st(-120.0), st(-100.0)) == "worse"
    assert rules.compare(st(-80.0), st(-100.0)) == "better"


# -- a stated number: within ±25%, inconclusive when sd >= |mean| ---------------------------


@pytest.mark.parametrize(
    "mean, verdict", [(62.5, "reproduced"), (62.6, "not"), (37.5, "reproduced"), (37.4, "not"), (50.0, "reproduced")]
)
def test_a_stated_number_at_the_band(mean, verdict):
    assert rules.matches(50.0, st(mean, sd=1.0)) == verdict


def test_a_spread_as_large_as_the_mean_is_inconclusive():
    assert rules.matches(50.0, st(62.5, sd=62.5)) == "inconclusive"  # sd == mean
    assert rules.matches(50.0, st(62.5, sd=62.4)) == "reproduced"  # just below
    assert rules.matches(50.0, st(50.0, sd=80.0)) == "inconclusive"  # even at the paper's number
    assert rules.matches(-10.0, st(-10.0, sd=10.0)) == "inconclusive"  # |mean|


@pytest.mark.parametrize(
    "verdicts, combined",
    [
        (["reproduced", "reproduced"], "reproduced"),
        (["reproduced", "not"], "partly"),
        (["inconclusive", "reproduced"], "partly"),
        (["inconclusive", "inconclusive"], "inconclusive"),
        (["inconclusive", "not"], "not"),
        (["not", "not"], "not"),
    ],
)
def test_combine(verdicts, combined):
    assert rules.combine(verdicts) == combined


@pytest.mark.parametrize(
    "ratio, verdict",
    [
        (10.0, "reproduced"),
        (25.0, "reproduced"),
        (9.99, "partly"),
        (1.01, "partly"),
        (1.0, "not"),
        (0.5, "not"),
        (None, "n/a"),
    ],
)
def test_very_slow_ratio(ratio, verdict):
    assert rules.slow_verdict(ratio) == verdict


# -- one rule per claim ------------------------------------------------------------------------


def test_ideal_verdict():
    ref = st(-10.0)  # tolerance 1
    assert rules.ideal_verdict(st(-11.0), ref, [st(-12.0)]) == "reproduced"
    assert rules.ideal_verdict(st(-11.01), ref, [st(-20.0)]) == "partly"  # order holds
    assert rules.ideal_verdict(st(-11.0), ref, [st(-10.5)]) == "partly"  # k inside, a baseline too
    assert rules.ideal_verdict(st(-12.0), ref, [st(-11.0)]) == "not"  # only a baseline inside
    assert rules.ideal_verdict(st(-15.0), ref, [st(-12.0)]) == "not"  # order broken
    assert not rules.ordering_holds(st(-15.0), [st(-12.0)])


def test_wrong_k_verdict():
    true = st(-10.0)  # tolerance 1 around the true k's mean
    assert rules.wrong_k_verdict({4: st(-11.01), 5: true, 6: st(-30.0)}, 5) == "reproduced"
    assert rules.wrong_k_worse({4: st(-11.0), 5: true, 6: st(-30.0)}, 5) == {4: False, 6: True}
    assert rules.wrong_k_verdict({4: st(-11.0), 5: true, 6: st(-30.0)}, 5) == "partly"
    assert rules.wrong_k_verdict({4: st(-11.0), 5: true, 6: st(-10.5)}, 5) == "not"
    assert rules.wrong_k_verdict({1: st(-30.0), 2: true, 3: st(-30.0)}, 2) == "reproduced"


def test_x_verdict():
    k = st(10.0)
    assert rules.x_verdict(st(9.0), k) == "reproduced"  # one number (cliff)
    assert rules.x_verdict(st(8.99), k) == "not"
    assert rules.x_verdict(st(9.0), k, st(9.0), k) == "reproduced"
    assert rules.x_verdict(st(9.0), k, st(8.99), k) == "partly"
    assert rules.x_verdict(st(8.99), k, st(9.0), k) == "partly"
    assert rules.x_verdict(st(8.99), k, st(8.99), k) == "not"


def test_mbs_verdict():
    k = st(-10.0)
    assert rules.mbs_verdict(st(-11.0), k) == "reproduced"  # at the tolerance below
    assert rules.mbs_verdict(st(-11.01), k) == "not"
    assert rules.mbs_verdict(st(-9.1), k) == "reproduced"  # k within 10% of |-9.1| below it
    assert rules.mbs_verdict(st(-8.9), k) == "partly"  # -10 < -8.9 - 0.89


def test_first_episode_verdicts_in_the_papers_order():
    ours = {5: st(60.0, sd=70.0), 10: st(43.7 * 1.25 + 0.1, sd=1.0), 15: st(51.3, sd=1.0)}
    verdicts = rules.first_episode_verdicts(ours)
    assert list(verdicts) == [15, 10, 5]
    assert verdicts == {15: "reproduced", 10: "not", 5: "inconclusive"}
    assert rules.combine(list(verdicts.values())) == "partly"


def test_settle_verdict():
    assert rules.settle_verdict([60, 40, 35], [1, 1, 1]) == "reproduced"  # 60 steps: inside
    assert rules.settle_verdict([61, 40, 35], [0, 0, 0]) == "partly"
    assert rules.settle_verdict([61, None, 100], [1, 2, 3]) == "partly"  # runs settle in episode 1
    assert rules.settle_verdict([61, None, 100], [0, 2, 3]) == "not"


def test_early_settle_verdict():
    assert rules.early_settle_verdict([8, 9, 10], 10) == "reproduced"  # 80% of 10
    assert rules.early_settle_verdict([7, 10, 10], 10) == "partly"
    assert rules.early_settle_verdict([0, 0, 0], 10) == "not"


def test_quick_verdict():
    assert rules.quick_verdict([st(150.0)], [0], 3000) == "reproduced"  # 5% of 3000
    assert rules.quick_verdict([st(150.1)], [0], 3000) == "partly"
    assert rules.quick_verdict([st(10.0)], [1], 3000) == "partly"  # a run never settled
    assert rules.quick_verdict([st(None)], [0], 3000) == "partly"


def test_known_delay_verdict():
    k, ideal = st(-10.0), st(-5.0)
    assert rules.known_delay_verdict(k, {"a": st(-20.0), "b": st(-11.01)}, ideal) == "reproduced"
    assert rules.known_delay_verdict(k, {"a": st(-20.0), "b": st(-11.0)}, ideal) == "partly"
    assert rules.known_delay_verdict(k, {"a": st(-20.0)}, st(-10.5)) == "partly"  # k reaches no delay
    assert rules.at_or_above(st(-10.5), {"k": k, "a": st(-20.0)}) == ["k"]
    assert rules.known_delay_verdict(k, {"a": st(-9.0)}, ideal) == "not"


def test_tie_majority():
    assert rules.tie_majority([0.6, 0.51]) == "ties"
    assert rules.tie_majority([0.4, 0.49]) == "not ties"
    assert rules.tie_majority([0.5, 0.6]) == "half"
    assert rules.tie_majority([None, 0.7]) == "half"  # no wrong choice counts as 0


def test_counterfactual_explains():
    paper = {"runs_with_long_last10": 3, "return_all": st(-40.0)}
    assert rules.counterfactual_explains(paper, {"runs_with_long_last10": 0, "return_all": st(-20.0)})
    assert not rules.counterfactual_explains(paper, {"runs_with_long_last10": 1, "return_all": st(-20.0)})
    assert not rules.counterfactual_explains(paper, {"runs_with_long_last10": 0, "return_all": st(-37.0)})
