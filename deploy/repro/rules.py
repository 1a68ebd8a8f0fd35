"""The verdict rules: pure functions of numbers and stat dicts ({mean, sd, n}).

Each claim of section 5 has one function here that turns the measured numbers into a
verdict; the report only words them. The paper's own numbers are quoted with their
section; `RULES` is the text the report prints above its table.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

PAPER_FIRST_EPISODE = {15: 51.3, 10: 43.7, 5: 52.0}  # section 5.1.1
PAPER_SETTLE_STEPS = 60  # section 5.1.1: "before 60 steps"
QUICK_SHARE = 0.05  # "quickly": within 5% of the run
PAPER_BAND = 0.25  # a stated number: within ±25%
SAME_REL = 0.10  # "as good as": within 10% of |mean(B)|
SLOW_RATIO = 10.0  # "very slow": >= 10x dSARSA(λ)k's time
SETTLED_RUNS = 0.8  # "finished before ...": 80% of the runs
VERDICTS = ("reproduced", "partly", "not", "inconclusive")

RULES = f"""\
Verdict rules (higher is better for returns and rewards; A ± B is mean ± sd over runs, se = sd/√runs):

* **"A as good as B"**: mean(A) ≥ mean(B) − max(2 se, {SAME_REL:.0%} |mean(B)|), with se that of the
  difference of the two means. "Better"/"worse" means outside that tolerance.
* **A number the paper states** (e.g. a first-episode length): **inconclusive (spread ≥ mean)**
  if our sd over runs is at least our mean, since one run can then land anywhere;
  otherwise **reproduced** if our mean is within ±{PAPER_BAND:.0%} of the paper's number, and
  **not** if it is outside that band. A claim made of several such numbers is reproduced if
  all are, partly if some are, inconclusive if all are inconclusive, and not otherwise.
* **"Very slow"** (MBS+R-max on the cliff): reproduced if one run takes at least
  {SLOW_RATIO:g}× as long as a dSARSA(λ)k run, partly if longer but less, not if no longer.
* Other rows state their rule in the row. A reason labelled **Hypothesis (not measured)**
  explains a number without our having measured the explanation."""


# -- the rules of RULES ------------------------------------------------------------------


def _se(st: Mapping) -> float:
    return st["sd"] / math.sqrt(st["n"]) if st["n"] > 1 else 0.0


def tolerance(a: Mapping, b: Mapping, rel: float = SAME_REL) -> float:
    """How far below B's mean A's may be and still count as good as B."""
    return max(2 * math.hypot(_se(a), _se(b)), rel * abs(b["mean"]))


def as_good(a: Mapping, b: Mapping, rel: float = SAME_REL) -> bool:
    """'A as good as B': mean(A) >= mean(B) - tolerance(A, B)."""
    return a["mean"] >= b["mean"] - tolerance(a, b, rel)


def compare(a: Mapping, b: Mapping) -> str:
    """'better', 'worse' or 'the same within the rule' for A against B."""
    if as_good(a, b) and as_good(b, a):
        return "the same within the rule"
    return "better" if a["mean"] > b["mean"] else "worse"


def matches(value: float, st: Mapping) -> str:
    """A number the paper states against our runs' mean ± sd."""
    if st["sd"] >= abs(st["mean"]):
        return "inconclusive"
    return "reproduced" if abs(st["mean"] - value) <= PAPER_BAND * abs(value) else "not"


def combine(verdicts: Sequence[str]) -> str:
    """One verdict for a claim made of several stated numbers."""
    if all(x == "reproduced" for x in verdicts):
        return "reproduced"
    if any(x == "reproduced" for x in verdicts):
        return "partly"
    if all(x == "inconclusive" for x in verdicts):
        return "inconclusive"
    return "not"


def slow_verdict(ratio: float | None) -> str:
    """'Very slow': one run's time over a dSARSA(λ)k run's (None: not timed)."""
    if ratio is None:
        return "n/a"
    return "reproduced" if ratio >= SLOW_RATIO else "partly" if ratio > 1 else "not"


# -- one function per claim --------------------------------------------------------------


def shift(st: Mapping, by: float) -> dict:
    """A stat with its mean moved by `by` (the reference minus the held steps)."""
    return {**st, "mean": st["mean"] + by}


def ordering_holds(k: Mapping, baselines: Sequence[Mapping]) -> bool:
    """dSARSA(λ)k's mean above every baseline's."""
    return all(k["mean"] > b["mean"] for b in baselines)


def ideal_verdict(k: Mapping, ref: Mapping, baselines: Sequence[Mapping]) -> str:
    """dSARSA(λ)k is as good as the no-delay reference, the baselines are not: reproduced;
    partly if only one half holds (the baselines' half only with dSARSA(λ)k above them)."""
    k_ok = as_good(k, ref)
    base_ok = all(not as_good(b, ref) for b in baselines)
    if k_ok and base_ok:
        return "reproduced"
    return "partly" if (base_ok and ordering_holds(k, baselines)) or k_ok else "not"


def wrong_k_worse(by_k: Mapping[int, Mapping], true_k: int) -> dict[int, bool]:
    """For each wrong k: is it worse than the true k beyond the tolerance?"""
    return {kk: not as_good(st, by_k[true_k]) for kk, st in by_k.items() if kk != true_k}


def wrong_k_verdict(by_k: Mapping[int, Mapping], true_k: int) -> str:
    """A wrong k converges very slowly: every wrong k worse than the true k."""
    worse = wrong_k_worse(by_k, true_k).values()
    return "reproduced" if all(worse) else "partly" if any(worse) else "not"


def x_verdict(x: Mapping, k: Mapping, x_last10: Mapping | None = None, k_last10: Mapping | None = None) -> str:
    """dSARSA(λ)X as good as dSARSA(λ)k over the run and (maze) over the last 10 episodes."""
    ok = as_good(x, k)
    if x_last10 is None:
        return "reproduced" if ok else "not"
    assert k_last10 is not None, "the last 10 episodes of both, or of neither"
    ok10 = as_good(x_last10, k_last10)
    return "reproduced" if ok and ok10 else "partly" if ok or ok10 else "not"


def mbs_verdict(mbs: Mapping, k: Mapping) -> str:
    """MBS+R-max as good as dSARSA(λ)k: equal within the rule; partly if MBS+R-max is better."""
    ge, le = as_good(mbs, k), as_good(k, mbs)
    return "reproduced" if ge and le else "partly" if ge else "not"


def first_episode_verdicts(by_kmax: Mapping[int, Mapping]) -> dict[int, str]:
    """Each stated first-episode length (PAPER_FIRST_EPISODE) against ours, in the paper's order."""
    return {m: matches(PAPER_FIRST_EPISODE[m], by_kmax[m]) for m in PAPER_FIRST_EPISODE}


def settle_verdict(settle_steps: Sequence[int | None], settled_in_episode1_runs: Sequence[int]) -> str:
    """'Converges before 60 steps': every mean curve settles by PAPER_SETTLE_STEPS;
    partly if one does, or if every kmax has a run settled within episode 1."""
    good = [s is not None and s <= PAPER_SETTLE_STEPS for s in settle_steps]
    if all(good):
        return "reproduced"
    return "partly" if any(good) or min(settled_in_episode1_runs) > 0 else "not"


def early_settle_verdict(settled_runs: Sequence[int], runs: int) -> str:
    """'Finished before the first three episodes end': at least SETTLED_RUNS of the runs
    settle for good that early, for every kmax; partly if any run does."""
    if min(settled_runs) >= SETTLED_RUNS * runs:
        return "reproduced"
    return "partly" if max(settled_runs) > 0 else "not"


def quick_verdict(settle: Sequence[Mapping], unsettled_runs: Sequence[int], steps: float) -> str:
    """'Converges quickly' (cliff): every run settles for good within QUICK_SHARE of the run."""
    quick = all(
        st["mean"] is not None and st["mean"] <= QUICK_SHARE * steps and u == 0 for st, u in zip(settle, unsettled_runs)
    )
    return "reproduced" if quick else "partly"


def known_delay_beats(k: Mapping, others: Mapping[str, Mapping]) -> dict[str, bool]:
    """Is dSARSA(λ)k better, beyond the tolerance, than each other algorithm?"""
    return {name: not as_good(st, k) for name, st in others.items()}


def at_or_above(ideal: Mapping, curves: Mapping[str, Mapping]) -> list[str]:
    """The curves as good as the no-delay reference."""
    return [name for name, st in curves.items() if as_good(st, ideal)]


def known_delay_verdict(k: Mapping, others: Mapping[str, Mapping], ideal: Mapping) -> str:
    """dSARSA(λ)k beats every other algorithm and all stay below the no-delay reference."""
    beats = known_delay_beats(k, others)
    above = at_or_above(ideal, {**others, "dSARSA(λ)k": k})
    if all(beats.values()) and not above:
        return "reproduced"
    return "partly" if any(beats.values()) else "not"


def tie_majority(shares: Sequence[float | None]) -> str:
    """'ties' if every share of ties is above half, 'not ties' if every one is below, else 'half'."""
    s = [x or 0.0 for x in shares]
    return "ties" if min(s) > 0.5 else "not ties" if max(s) < 0.5 else "half"


def counterfactual_explains(paper: Mapping, greedy: Mapping) -> bool:
    """The warm-up diagnostic: the greedy-bootstrap counterfactual removes the long tail
    the paper's rule has, and is better than it beyond the tolerance."""
    tail_gone = paper["runs_with_long_last10"] > 0 and greedy["runs_with_long_last10"] == 0
    return tail_gone and not as_good(paper["return_all"], greedy["return_all"])
