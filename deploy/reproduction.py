"""The reproduction report: the paper's section-5 claims beside our measured numbers.

Everything numeric here is read from the `dsarsa figures` summary; nothing is typed in
except the paper's own numbers (quoted, with their section) and the verdict rules
(`RULES`, printed at the top of the report). Every reason is assembled from flags and
numbers computed here; where a reason explains a number without having measured the
explanation, it says "Hypothesis (not measured)".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

PAPER_FIRST_EPISODE = {15: 51.3, 10: 43.7, 5: 52.0}     # section 5.1.1
PAPER_SETTLE_STEPS = 60                                  # section 5.1.1: "before 60 steps"
QUICK_SHARE = 0.05                                       # "quickly": within 5% of the run
PAPER_BAND = 0.25                                        # a stated number: within ±25%
SLOW_RATIO = 10.0                                        # "very slow": >= 10x dSARSA(λ)k's time
VERDICTS = ("reproduced", "partly", "not", "inconclusive")

RULES = f"""\
Verdict rules (higher is better for returns and rewards; A ± B is mean ± sd over runs, se = sd/√runs):

* **"A as good as B"**: mean(A) ≥ mean(B) − max(2 se, 10% |mean(B)|), with se that of the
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


def _m(st: dict | None, nd: int = 1) -> str:
    if not st or st.get("mean") is None:
        return "n/a"
    return f"{st['mean']:.{nd}f} ± {st['sd']:.{nd}f}"


def _se(st: dict) -> float:
    return st["sd"] / math.sqrt(st["n"]) if st["n"] > 1 else 0.0


def as_good(a: dict, b: dict, rel: float = 0.10) -> bool:
    tol = max(2 * math.hypot(_se(a), _se(b)), rel * abs(b["mean"]))
    return a["mean"] >= b["mean"] - tol


def _tol(a: dict, b: dict, rel: float = 0.10) -> float:
    return max(2 * math.hypot(_se(a), _se(b)), rel * abs(b["mean"]))


def matches(value: float, st: dict) -> str:
    """A number the paper states against our runs' mean ± sd (see RULES)."""
    if st["sd"] >= abs(st["mean"]):
        return "inconclusive"
    return "reproduced" if abs(st["mean"] - value) <= PAPER_BAND * abs(value) else "not"


def combine(verdicts: Sequence[str]) -> str:
    """One verdict for a claim made of several stated numbers (see RULES)."""
    if all(x == "reproduced" for x in verdicts):
        return "reproduced"
    if any(x == "reproduced" for x in verdicts):
        return "partly"
    if all(x == "inconclusive" for x in verdicts):
        return "inconclusive"
    return "not"


def _shift(st: dict, by: float) -> dict:
    return {**st, "mean": st["mean"] + by}


class _View:
    """Read the summary by figure and curve label."""

    def __init__(self, summary: dict):
        self.s = summary
        self.f = summary["figures"]
        self.d = summary.get("diagnostics", {})

    def has(self, *keys: str) -> bool:
        return all(k in self.f for k in keys)

    def c(self, fig: str, label: str) -> dict:
        return self.f[fig]["curves"][label]

    def metric(self, fig: str) -> str:
        return "return_all" if self.f[fig]["kind"] == "episodes" else "reward_all"

    def setting(self, fig: str, label: str) -> dict:
        return next(st for st in self.s["settings"] if st["figure"] == fig and st["curve"] == label)

    def held(self, fig: str, label: str) -> int:
        """Steps of each episode the hold prefill makes unavoidable: the initial true delay."""
        st = self.setting(fig, label)
        if st["prefill"] != "hold":
            return 0
        return int(str(st["delay"]).split(",")[0].split("@")[0])


_WORLDS = (("fig2", "fig3", "fig4", "W-maze", 15), ("fig5", "fig6", "fig7", "noisy W-maze", 5),
           ("fig9", "fig10", "fig11", "cliff edge", 15), ("fig12", "fig13", "fig14", "noisy cliff edge", 15))


def _labels(fig: str, v: _View) -> dict:
    labels = list(v.f[fig]["curves"])
    pick = lambda start: next(lb for lb in labels if lb.startswith(start))  # noqa: E731
    dsarsa = [lb for lb in labels if lb.startswith("dSARSA(λ) (")]
    return {"ideal": pick("Sarsa(λ) with no delay"), "sarsa": "Sarsa(λ)", "dsarsa": dsarsa,
            "mbs": "MBS+R-max", "k": pick("dSARSA(λ)k"), "x": pick("dSARSA(λ)X")}


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.0%}"


def _early(v: _View, cmp_: str) -> dict | None:
    """The early-predict ablation's dSARSA(λ)k curve for a maze comparison figure."""
    label = {"fig2": "dSARSA(λ)k, early predict",
             "fig5": "noisy W-maze, dSARSA(λ)k, early predict"}.get(cmp_)
    if label is None or not v.has("early") or label not in v.f["early"]["curves"]:
        return None
    return v.c("early", label)


def _ideal_reason(v: _View, cmp_: str, name: str, k: dict, kc: dict, ref: dict, ideal_c: dict,
                  held: int, order: bool, verdict: str, hold_opt: float | None) -> str:
    maze = v.f[cmp_]["kind"] == "episodes"
    gap, tol = ref["mean"] - k["mean"], _tol(k, ref)
    if verdict == "reproduced":
        return "dSARSA(λ)k is within the rule of the reference; Sarsa(λ) and dSARSA(λ) are not."
    if not order:
        return "The ordering does not hold: see the numbers."
    head = (f"Measured: the ordering holds, but dSARSA(λ)k is {gap:.2f} below the reference "
            f"(rule's tolerance {tol:.2f})")
    if not maze:
        return head + (". Hypothesis (not measured): with noise each of the k pending actions may slip, "
                       "so the predicted state ŝ_(n+k) is often wrong." if "noisy" in name else ".")
    parts = [head + f", {gap / max(held + 2, 1):.1f}× the k+2 = {held + 2} warm-up steps of an episode."]
    e = _early(v, cmp_)
    if e is not None:
        ref10 = _shift(ideal_c["return_last10"], -held)
        all_ok, last_ok = as_good(e["return_all"], ref), as_good(e["return_last10"], ref10)
        same = as_good(e["return_all"], k) and as_good(k, e["return_all"])
        parts.append(
            f"With --early-predict (ablation) dSARSA(λ)k gets {_m(e['return_all'])} over all episodes "
            f"({'within' if all_ok else 'outside'} the tolerance; "
            f"{'the same as without, within the rule' if same else 'different from ' + _m(k) + ' without'}) "
            f"and {_m(e['return_last10'], 2)} over the last 10 ({'within' if last_ok else 'outside'} the rule "
            f"of the reference's last 10 minus {held}, {ref10['mean']:.2f}"
            + (f"; hold optimum {-(hold_opt + held):.2f} = {held} held steps + mean shortest path "
               f"{hold_opt:.2f}" if hold_opt is not None and "noisy" not in name else "") + ").")
        if same:
            parts.append("So the warm-up does not explain this gap. Hypothesis (not measured): with noise "
                         "each of the k pending actions may slip, so the predicted state ŝ_(n+k) is often wrong.")
    d = v.d.get("warmup_wmaze") if cmp_ == "fig2" else None
    if d:
        p, g, ep = d["paper"], d["greedy_bootstrap"], d["early_predict"]
        parts.append(
            f"Last 10 episodes of each run, steps above the hold optimum (k + shortest path from s_0): median "
            f"{p['excess_last10_median']:.0f}, mean {p['excess_last10_mean']:.1f}; {p['runs_with_long_last10']} "
            f"of {d['runs']} runs have an episode of ≥ {p['long_at']} steps (longest {p['longest_last10']}): "
            f"late limit cycles. Diagnostic counterfactual (not the paper's algorithm): in the k+1 updates per "
            f"episode whose bootstrapped action a_(n−k−1) was chosen in the warm-up (on Q(s_n), line 25, not for "
            f"the state where it was applied), bootstrap on max_a Q(s_(n−1), a) instead: all episodes "
            f"{_m(g['return_all'])}, last 10 {_m(g['return_last10'], 2)}, {g['runs_with_long_last10']} runs with "
            f"an episode ≥ {g['long_at']} (longest {g['longest_last10']}), median excess "
            f"{g['excess_last10_median']:.0f}. With --early-predict: median excess {ep['excess_last10_median']:.0f}, "
            f"longest {ep['longest_last10']}.")
        tail_gone = p["runs_with_long_last10"] > 0 and g["runs_with_long_last10"] == 0
        better = not as_good(p["return_all"], g["return_all"])
        if tail_gone and better:
            parts.append(
                f"So, by this counterfactual: those Sarsa targets (Algorithm 1 line 18 reads Q(s_(n−1), a_(n−k−1)) with a "
                f"misdirected action) cause the long tail and {g['return_all']['mean'] - p['return_all']['mean']:.1f} "
                f"of the {gap:.1f}; the warm-up actions themselves cost the remaining median "
                f"{g['excess_last10_median']:.0f} steps per late episode, which early predict removes. "
                "Hypothesis (not traced step by step): with α = 1 one such target overwrites a good pair's value, "
                "and greedy Sarsa(λ) (γ = 0.5, so values of nearby states differ little) then prefers a "
                "worse action and can cycle until the cycle's values fall.")
        else:
            parts.append("Hypothesis (not supported by the counterfactual above): the misdirected warm-up "
                         "actions as Sarsa targets cause the gap.")
    return " ".join(parts)


def claims(summary: dict) -> list[dict]:
    """Every checked claim: the paper's statement, our numbers, a verdict and the reason."""
    v = _View(summary)
    out: list[dict] = []
    maze_world = v.f.get("fig1", {}).get("world", {})
    hold_opt = maze_world.get("mean_steps_to_goal")
    for cmp_, wrong, delay, name, kmax in _WORLDS:
        if not v.has(cmp_):
            continue
        L, met = _labels(cmp_, v), v.metric(cmp_)
        maze = v.f[cmp_]["kind"] == "episodes"
        cfg0 = next(st for st in v.s["settings"] if st["figure"] == cmp_)
        what = (f"mean return over the {cfg0['episodes']} episodes" if maze else
                f"mean reward per step over the {cfg0['steps']} steps")
        kc = v.c(cmp_, L["k"])
        ideal_c = v.c(cmp_, L["ideal"])
        ideal, k = ideal_c[met], kc[met]
        held = v.held(cmp_, L["k"]) if maze else 0
        ref = _shift(ideal, -held)          # the hold prefill: k steps of every maze episode are lost
        base = {lb: v.c(cmp_, lb)[met] for lb in [L["sarsa"], *L["dsarsa"]]}
        a_ok = as_good(k, ref)
        b_ok = all(not as_good(b, ref) for b in base.values())
        order = all(k["mean"] > b["mean"] for b in base.values())
        verdict = "reproduced" if a_ok and b_ok else "partly" if (b_ok and order) or a_ok else "not"
        ours = (f"{what}: Sarsa(λ) no delay {_m(ideal)}"
                + (f" (minus the {held} held steps: {ref['mean']:.1f})" if held else "")
                + f"; dSARSA(λ)k {_m(k)}; Sarsa(λ) {_m(base['Sarsa(λ)'])}; "
                + "; ".join(f"{lb} {_m(base[lb])}" for lb in L["dsarsa"]))
        out.append(dict(id=f"{cmp_}-ideal", figure=cmp_, world=name,
                        paper="dSARSA(λ)k with the true k is as good as Sarsa(λ) with no delay, "
                              "while dSARSA(λ) and Sarsa(λ) are not (5.1.1; 5.2: same tendency).",
                        ours=ours, verdict=verdict,
                        reason=_ideal_reason(v, cmp_, name, k, kc, ref, ideal_c, held, order, verdict,
                                             hold_opt)))

        if v.has(wrong):
            W = {kk: v.c(wrong, f"dSARSA(λ)k (k={kk})") for kk in (4, 5, 6)}
            worse = {kk: not as_good(W[kk][met], W[5][met]) for kk in (4, 6)}
            verdict = "reproduced" if all(worse.values()) else "partly" if any(worse.values()) else "not"
            ours = "; ".join(f"k={kk} {_m(W[kk][met])}" for kk in (4, 5, 6)) + f" ({what})"
            if maze:
                ours += "; episodes cut at the cap: " + ", ".join(
                    f"k={kk} {W[kk]['truncated_episodes']}" for kk in (4, 5, 6))
            close = [kk for kk in (4, 6) if not worse[kk]]
            reason = ("Both wrong delays are worse than k = 5 beyond the rule's tolerance."
                      if not close else
                      f"Measured: k = {' and '.join(map(str, close))} is within the rule of k = 5 here. "
                      "Not investigated further.")
            out.append(dict(id=f"{wrong}-wrongk", figure=wrong, world=name,
                            paper="dSARSA(λ)k with a wrong k (4, 6) converges very slowly compared "
                                  "to the true k = 5 (5.1.1).",
                            ours=ours, verdict=verdict, reason=reason))

        x = v.c(cmp_, L["x"])
        ok = as_good(x[met], k)
        extra = ""
        ok10 = None
        if maze:
            ok10 = as_good(x["return_last10"], kc["return_last10"])
            extra = f"; last 10 episodes: dSARSA(λ)X {_m(x['return_last10'])}, dSARSA(λ)k {_m(kc['return_last10'])}"
            verdict = "reproduced" if ok and ok10 else "partly" if ok or ok10 else "not"
        else:
            verdict = "reproduced" if ok else "not"
        share = x["true_k_share"]["mean"]
        ties = v.d.get({"fig2": "ties_fig4", "fig5": "ties_fig7"}.get(cmp_, ""), {}).get(L["x"])
        tie_txt = (f" Of its other choices after warm-up, {_pct(ties['all_tie_share'])} "
                   f"({ties['all_ties']} of {ties['all_wrong_choices']}, all runs) were exact confidence ties "
                   "with slave 5 broken at random; the rest were slaves with a higher confidence."
                   if ties else "")
        if verdict == "reproduced":
            reason = (f"Measured: the master chooses slave 5 on {share:.0%} of the steps after warm-up, and "
                      "the return is within the rule of dSARSA(λ)k." + tie_txt)
        else:
            facts = [f"over all {'episodes' if maze else 'steps'}: {'within' if ok else 'outside'} the rule"]
            if ok10 is not None:
                facts.append(f"last 10 episodes: {'within' if ok10 else 'outside'} the rule")
            reason = (f"Measured: dSARSA(λ)X against dSARSA(λ)k, {'; '.join(facts)}. The master chooses "
                      f"slave 5 on {share:.0%} of the steps after warm-up." + tie_txt
                      + (" Under the episode scope the confidences restart every episode (see the scope "
                         "ablation)." if maze else ""))
        out.append(dict(id=f"{cmp_}-x", figure=cmp_, world=name,
                        paper=f"dSARSA(λ)X (kmax={kmax}) learns as quickly as dSARSA(λ)k with the true k.",
                        ours=f"{what}: dSARSA(λ)X {_m(x[met])}, dSARSA(λ)k {_m(k)}{extra}; "
                             f"true k chosen on {_m(x['true_k_share'], 2)} of the steps (warm-up left out)",
                        verdict=verdict, reason=reason))

        mbs = v.c(cmp_, L["mbs"])
        ge, le = as_good(mbs[met], k), as_good(k, mbs[met])
        verdict = "reproduced" if ge and le else "partly" if ge else "not"
        if verdict == "reproduced":
            reason = "Equal within the rule."
        elif not ge:
            reason = "Measured: MBS+R-max is worse than dSARSA(λ)k beyond the rule's tolerance."
        else:
            ideal_ok = as_good(ideal, mbs[met])
            parts = [f"Measured: MBS+R-max is better beyond the rule's tolerance; Sarsa(λ) with no delay "
                     f"({_m(ideal)}) is {'as good as' if ideal_ok else 'also below'} MBS+R-max."]
            e = _early(v, cmp_) if maze else None
            if e is not None:
                closes = as_good(e["return_all"], mbs[met])
                same = as_good(e["return_all"], k) and as_good(k, e["return_all"])
                parts.append(f"With --early-predict dSARSA(λ)k gets {_m(e['return_all'])}, "
                             + ("as good as MBS+R-max: the warm-up explains the gap." if closes else
                                "the same as without within the rule: the warm-up does not explain the gap."
                                if same else "better than without but still below MBS+R-max: the warm-up "
                                "explains part of the gap."))
            parts.append("Hypothesis (not measured): MBS+R-max plans with the model it has after K1 visits per "
                         "pair (T = 10 value-iteration steps), while dSARSA(λ)k learns values by "
                         + ("greedy Sarsa(λ) step by step." if maze else
                            "Sarsa(λ) under its softmax policy, which keeps exploring."))
            reason = " ".join(parts)
        out.append(dict(id=f"{cmp_}-mbs", figure=cmp_, world=name,
                        paper="MBS+R-max is as good as dSARSA(λ)k (5.1.1, 6: \"dSARSA(λ)k performs as "
                              "accurate as MBS+R-max\"); not run on the cliff by the paper.",
                        ours=f"{what}: MBS+R-max {_m(mbs[met])}, dSARSA(λ)k {_m(k)}",
                        verdict=verdict, reason=reason))

        if v.has(delay):
            out += _delay_claims(v, cmp_, delay, name, maze, L)
    if v.has("fig5"):
        L, met = _labels("fig5", v), "return_all"
        k = v.c("fig5", L["k"])[met]
        ideal = v.c("fig5", L["ideal"])[met]
        others = {lb: v.c("fig5", lb)[met] for lb in [L["sarsa"], *L["dsarsa"], L["mbs"]]}
        beats = {lb: not as_good(st, k) for lb, st in others.items()}
        above = [lb for lb, st in {**others, "dSARSA(λ)k": k}.items() if as_good(st, ideal)]
        verdict = ("reproduced" if all(beats.values()) and not above else
                   "partly" if any(beats.values()) else "not")
        n_ep = next(st for st in v.s["settings"] if st["figure"] == "fig5")["episodes"]
        won = [lb for lb, b in beats.items() if b]
        lost = [lb for lb, b in beats.items() if not b]
        reason = (f"Measured: dSARSA(λ)k is better, beyond the rule's tolerance, than {', '.join(won) or 'none'}"
                  + (f"; not than {', '.join(lost)}" if lost else "")
                  + (f". As good as or above Sarsa(λ) with no delay, within the rule: {', '.join(above)}."
                     if above else ". All stay below Sarsa(λ) with no delay."))
        out.append(dict(id="fig5-known", figure="fig5", world="noisy W-maze",
                        paper="With known delay, dSARSA(λ)k is more efficient than the other algorithms; "
                              "all stay below Sarsa(λ) with no delay (5.1.2).",
                        ours=f"mean return over the {n_ep} episodes: dSARSA(λ)k {_m(k)}; "
                             + "; ".join(f"{lb} {_m(st)}" for lb, st in others.items())
                             + f"; no delay {_m(ideal)}",
                        verdict=verdict, reason=reason))
    t = summary.get("timing", {}).get("cliff_one_run_seconds")
    if t:
        mbs_s, k_s = t.get("MBS+R-max"), t.get("dSARSA(λ)k (k=5)")
        ratio = mbs_s / k_s if mbs_s and k_s else None
        verdict = ("n/a" if ratio is None else "reproduced" if ratio >= SLOW_RATIO else
                   "partly" if ratio > 1 else "not")
        h = v.f.get("fig8", {}).get("world", {}).get("h", "h")
        out.append(dict(id="fig9-mbs-time", figure="fig9", world="cliff edge",
                        paper="MBS+R-max \"was very slow so that it could not be executed for cliff edge "
                              "problem\" (5).",
                        ours="one run of " + f"{summary['timing']['cliff_steps_per_run']} steps, alone in one "
                             "process: " + "; ".join(f"{lb} {s_:.2f} s" for lb, s_ in t.items()),
                        verdict=verdict,
                        reason=(f"Measured: one MBS+R-max run takes {ratio:.2f}× the time of a dSARSA(λ)k run "
                                f"(rule: very slow at ≥ {SLOW_RATIO:g}×). " if ratio is not None else "")
                        + f"Our MBS+R-max plans over the {h} undelayed states only (the delayed actions are "
                          "simulated, not added to the state) and replans only when a pair becomes known; the "
                          "paper does not describe its implementation, so why it was slow there is not known."))
    return out


def _delay_claims(v: _View, cmp_: str, delay: str, name: str, maze: bool, L: dict) -> list[dict]:
    D = v.f[delay]
    curves = {m_: D["curves"][f"dSARSA(λ)X (kmax={m_})"] for m_ in (5, 10, 15)}
    settle = D.get("mean_curve_settle", {})
    ties = v.d.get(f"ties_{delay}", {})
    tie_line = ""
    if ties:
        tt = [ties.get(f"dSARSA(λ)X (kmax={m_})") for m_ in (5, 10, 15)]
        if all(tt):
            tie_line = ("share of the wrong choices after warm-up that were exact confidence ties with slave 5 "
                        "(kmax 5 / 10 / 15; re-run with the core objects): all episodes "
                        + " / ".join(_pct(t_["all_tie_share"]) for t_ in tt)
                        + f", first {tt[0]['early_episodes']} episodes "
                        + " / ".join(_pct(t_["early_tie_share"]) for t_ in tt))
    scope_txt = ""
    if v.has("scope"):
        w = "W-maze" if delay == "fig4" else "noisy W-maze"
        run_c, ep_c = v.c("scope", f"{w}, scope run"), v.c("scope", f"{w}, scope episode")
        scope_txt = (f" With the run scope (ablation, kmax {v.setting('scope', f'{w}, scope run')['kmax']}) the "
                     f"true k share after warm-up is {_m(run_c['true_k_share'], 2)}, against "
                     f"{_m(ep_c['true_k_share'], 2)} with the episode scope.")

    def tie_reason(tt: list) -> str:
        if not tt or not all(tt):
            return " The wrong choices were not broken down into ties (diagnostic not run)."

        def most(key: str) -> str:
            shares = [t_[key] or 0.0 for t_ in tt]
            return ("most are exact confidence ties with slave 5 that the master's random tie-break gave "
                    "to another slave" if min(shares) > 0.5 else
                    "most are not ties: another slave had a strictly higher confidence than slave 5"
                    if max(shares) < 0.5 else "ties are about half")
        return (f" Measured, of the wrong choices after warm-up: over all episodes {most('all_tie_share')}; "
                f"in the first {tt[0]['early_episodes']} episodes {most('early_tie_share')}.")

    tt = [ties.get(f"dSARSA(λ)X (kmax={m_})") for m_ in (5, 10, 15)] if ties else []
    out = []
    if maze and cmp_ == "fig2":
        rows = [(m_, curves[m_]["first_episode_steps"]) for m_ in (15, 10, 5)]
        rows = [(m_, st, matches(PAPER_FIRST_EPISODE[m_], st)) for m_, st in rows]
        verdict = combine([r[2] for r in rows])
        inc = [str(m_) for m_, _, vv in rows if vv == "inconclusive"]
        far = [str(m_) for m_, _, vv in rows if vv == "not"]
        near = [str(m_) for m_, _, vv in rows if vv == "reproduced"]
        bits = []
        if inc:
            bits.append(f"kmax {', '.join(inc)}: the spread over runs is at least the mean, so the comparison "
                        "is inconclusive")
        if far:
            bits.append(f"kmax {', '.join(far)}: our mean is outside the paper's ±{PAPER_BAND:.0%}")
        if near:
            bits.append(f"kmax {', '.join(near)}: within ±{PAPER_BAND:.0%}")
        out.append(dict(id="fig4-first", figure=delay, world=name,
                        paper="dSARSA(λ)X's first episode takes 51.3 / 43.7 / 52.0 steps for "
                              "kmax 15 / 10 / 5 (5.1.1).",
                        ours="; ".join(f"kmax {m_}: {_m(st)} ({'inconclusive (spread ≥ mean)' if vv == 'inconclusive' else vv})"
                                       for m_, st, vv in rows),
                        verdict=verdict,
                        reason="Measured: " + "; ".join(bits) + ". The first episode is an untrained greedy "
                               "walk from a random start, and our W-maze is a reconstruction (Readings), so "
                               "absolute lengths need not agree."))
        ok60 = [settle.get(f"dSARSA(λ)X (kmax={m_})") for m_ in (5, 10, 15)]
        good = [s_ is not None and s_ <= PAPER_SETTLE_STEPS for s_ in ok60]
        ep1 = [curves[m_]["settled_within_episode1_runs"] for m_ in (5, 10, 15)]
        verdict = "reproduced" if all(good) else "partly" if any(good) or min(ep1) > 0 else "not"
        late = [str(m_) for m_, g_ in zip((5, 10, 15), good) if not g_]
        out.append(dict(id="fig4-settle", figure=delay, world=name,
                        paper="The predicted delay converges to 5 before 60 steps for kmax 5, 10, 15, "
                              "so the estimate is done before the first episode ends (5.1.1).",
                        ours="mean curve within 0.5 of 5 from step (kmax 5 / 10 / 15): "
                             + " / ".join("never" if s_ is None else str(s_) for s_ in ok60)
                             + f" (plot horizon {D['horizon']}); runs whose choice is 5 on every "
                               "step after warm-up to the end of episode 1: "
                             + " / ".join(f"{n_} of {curves[m_]['runs']}" for n_, m_ in zip(ep1, (5, 10, 15)))
                             + "; true k share after warm-up: "
                             + " / ".join(_m(curves[m_]["true_k_share"], 2) for m_ in (5, 10, 15))
                             + (f"; {tie_line}" if tie_line else ""),
                        verdict=verdict,
                        reason=(f"Measured: the mean curve settles after step {PAPER_SETTLE_STEPS} for kmax "
                                f"{', '.join(late)}. " if late else "")
                        + "Under the paper's episode scope every episode restarts the estimate."
                        + tie_reason(tt) + scope_txt))
    elif maze:
        three = [curves[m_]["settled_in_first_three_episodes"] for m_ in (5, 10, 15)]
        runs = curves[5]["runs"]
        verdict = "reproduced" if min(three) >= 0.8 * runs else "partly" if max(three) > 0 else "not"
        scope = ""
        if v.has("scope"):
            sc = v.c("scope", "noisy W-maze, scope run")
            scope = (f"; with the run scope (kmax 5): {sc['settled_in_first_three_episodes']} of "
                     f"{sc['runs']} runs, true k share {_m(sc['true_k_share'], 2)}")
        out.append(dict(id="fig7-settle", figure=delay, world=name,
                        paper="In the noisy W-maze the estimate is finished before the first three "
                              "episodes end (5.1.2).",
                        ours="runs whose choice is 5 on every step after warm-up from before the end "
                             "of episode 3 through episode 10 (kmax 5 / 10 / 15): "
                             + " / ".join(f"{n_} of {runs}" for n_ in three)
                             + "; true k share after warm-up: "
                             + " / ".join(_m(curves[m_]["true_k_share"], 2) for m_ in (5, 10, 15))
                             + scope + (f"; {tie_line}" if tie_line else ""),
                        verdict=verdict,
                        reason="Rule: reproduced if at least 80% of the runs settle for good before episode 3 "
                               "ends. The estimate is restarted every episode (episode scope)."
                               + tie_reason(tt) + scope_txt
                               + " Hypothesis (not measured): with slip 0.3 slave 5's own predictions miss, so "
                                 "another slave can lead it for a while."))
    else:
        kc = v.f[cmp_]["curves"][L["k"]]
        steps = kc["total_steps"] / max(kc["runs"], 1)
        sts = {m_: curves[m_]["settle_step"] for m_ in (5, 10, 15)}
        quick = all(st["mean"] is not None and st["mean"] <= QUICK_SHARE * steps
                    and curves[m_]["settle_unsettled_runs"] == 0 for m_, st in sts.items())
        out.append(dict(id=f"{delay}-settle", figure=delay, world=name,
                        paper="For unknown k, dSARSA(λ)X converges to the real value quickly (5.2.1, "
                              "5.2.2).",
                        ours="step after which the choice is 5 for the rest of the run (kmax 5 / 10 / "
                             "15): " + " / ".join(_m(sts[m_]) for m_ in (5, 10, 15))
                             + f" of {steps:.0f}; true k share: "
                             + " / ".join(_m(curves[m_]["true_k_share"], 2) for m_ in (5, 10, 15)),
                        verdict="reproduced" if quick else "partly",
                        reason=f"Rule: settled for good within {QUICK_SHARE:.0%} of the run in every run. "
                               "The cliff is one endless episode, so the confidence is never reset."))
    return out


_READINGS = """\
Where the paper is silent or ambiguous, we took these readings (all are settings or documented
choices in the code, none is hidden):

* **W-maze layout.** Figure 1 cannot be recovered from the paper. We use our reconstruction
  `envsvc/data/wmaze.txt` ({cells} free cells on a {rows}x{cols} grid; mean shortest path
  from a uniform start {mean_dist:.2f} steps, longest {max_dist}). Starts are uniform over the
  free non-goal cells. Absolute episode lengths therefore differ from the paper's.
* **h = 10** cliff states; the reward is +i for the state *after* the step.
* **Prefill `hold`.** Until the first command arrives (the first k steps of each episode) the
  world holds: the agent stays put and the step costs (maze) or pays (cliff) as usual. On the
  maze this makes k = {held} steps of every delayed episode unavoidable, so we compare with the
  no-delay reference minus {held}.
* **Confidence scope `episode`**: t and T are reset every episode ("insert before line 9" sits
  inside the episode loop). The ablation below runs the `run` scope.
* **Unseen pair → stay**: Predict returns s itself for a pair never memorized; **ties in P̂ →
  the lowest state index**. Ties between slaves' confidences are broken uniformly at random
  (Algorithm 2 line 8).
* **Terminal update on**: the transition into the goal is learned (Algorithm 1 as written never
  updates on an episode's last steps).
* **Schuitema's dSARSA(λ)**: acts on Q(s_n, ·), replacing traces *without* clearing the other
  actions (our reading of footnote 1). Its policy is softmax β = 0.1 on the noiseless maze,
  greedy on the noisy maze (5.1.2: "greedy for all"), and the world's softmax on the cliff (the
  paper names none).
* **MBS+R-max**: R_max = 0 on the maze (the value at the goal; every step costs -1) and h on the
  cliff; the discount is the world's γ (0.5 maze, 0.2 cliff); T = 10 value-iteration steps; K1 = 1
  noiseless, 10 noisy; a pair's model is its first K1 outcomes.
* **Noise**: the action is replaced by one of the other actions uniformly (0.3 maze, so 0.1 each;
  0.1 cliff, so 0.05 each). A hold never slips.
* **Budgets**: a maze episode is cut at {max_steps} steps (counted as a return of -{max_steps});
  no per-figure cap was needed (the whole set fits the time target). The cliff is one endless
  episode of {cliff_steps} steps.
* **Figures 4, 7, 11, 14**: x is the step counted over episodes; we plot the first {horizons}
  steps; "warm-up" means the first k+2 = {warm} steps of each episode, where slave {held} has
  made no prediction yet and cannot be chosen on merit.
"""


def _settings_table(summary: dict) -> str:
    head = ("| figure | curve | world | delay | algo | k / kmax | α | γ | λ | policy | T, K1 | "
            "episodes / steps | max steps | runs | extras |")
    lines = [head, "|" + "---|" * 15]
    for s in summary["settings"]:
        kk = f"kmax {s['kmax']}" if s["algo"] == "dsarsa-x" else f"k {s['k']}"
        tk = f"{s['rmax_t']}, {s['rmax_k1']}" if s["algo"] == "mbs-rmax" else ""
        budget = f"{s['episodes']} ep." if s["episodes"] else f"{s['steps']} steps"
        extras = []
        if s["confidence_scope"] != "episode":
            extras.append(f"scope {s['confidence_scope']}")
        if s["confidence_window"]:
            extras.append(f"W {s['confidence_window']}")
        if s["early_predict"]:
            extras.append("early predict")
        if s["prefill"] != "hold":
            extras.append(f"prefill {s['prefill']}")
        lines.append(f"| {s['figure']} | {s['curve']} | {s['world']} (slip {s['slip']:g}) | {s['delay']} | "
                     f"{s['algo']} | {kk} | {s['alpha']:g} | {s['gamma']:g} | {s['lam']:g} | {s['policy']} | "
                     f"{tk} | {budget} | {s['max_steps'] or ''} | {s['runs']} | {', '.join(extras)} |")
    return "\n".join(lines)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _compare(a: dict, b: dict) -> str:
    """'better', 'worse' or 'the same within the rule' for a against b."""
    if as_good(a, b) and as_good(b, a):
        return "the same within the rule"
    return "better" if a["mean"] > b["mean"] else "worse"


def _ablations(v: _View, rel: str) -> str:
    parts = []
    if v.has("scope"):
        c = v.f["scope"]["curves"]
        rows = [(lb, _m(m["true_k_share"], 2), _m(m["settle_step"]), str(m["settle_unsettled_runs"]),
                 _m(m["return_all"]), _m(m["return_last10"])) for lb, m in c.items()]
        verdicts = "; ".join(
            f"{w}: the run scope is {_compare(c[f'{w}, scope run']['return_all'], c[f'{w}, scope episode']['return_all'])} "
            f"in mean return, and settles at step {_m(c[f'{w}, scope run']['settle_step'])} instead of "
            f"{_m(c[f'{w}, scope episode']['settle_step'])}"
            for w in ("W-maze", "noisy W-maze"))
        parts.append(
            "### Confidence scope: episode (paper) vs run\n\n"
            f"![scope]({rel}/scope.png)\n\n"
            "dSARSA(λ)X with each slave's t and T kept for the whole run instead of reset every episode. "
            "'Settled' is the first step after which the choice is 5 on every step (leaving out each "
            "episode's k+2 warm-up steps) to the end of episode 10.\n\n"
            + _table(("curve", "true k share after warm-up", "settled at step", "runs never settled",
                      "mean return, all episodes", "last 10 episodes"), rows)
            + f"\n\n{verdicts}. Keeping the evidence across episodes ends the per-episode re-estimation; "
              "what it does to the return is in the table.\n")
    if v.has("early"):
        c = v.f["early"]["curves"]
        rows = [(lb, _m(m["return_all"]), _m(m["return_last10"]), _m(m["first_episode_steps"]))
                for lb, m in c.items()]
        pairs = [("dSARSA(λ)k, early predict", "dSARSA(λ)k, wait until n ≥ k+2", "W-maze, dSARSA(λ)k"),
                 ("dSARSA(λ)X, early predict", "dSARSA(λ)X, wait until n ≥ k+2", "W-maze, dSARSA(λ)X"),
                 ("noisy W-maze, dSARSA(λ)k, early predict", "noisy W-maze, dSARSA(λ)k, wait until n ≥ k+2",
                  "noisy W-maze, dSARSA(λ)k")]
        verdicts = "; ".join(f"{name}: early predict is {_compare(c[a]['return_all'], c[b]['return_all'])} in "
                             f"mean return and {_compare(c[a]['return_last10'], c[b]['return_last10'])} over "
                             "the last 10 episodes" for a, b, name in pairs if a in c and b in c)
        parts.append(
            "### --early-predict off (paper) vs on\n\n"
            f"![early]({rel}/early.png)\n\n"
            "With the hold prefill the pending actions are known from step 0, so a slave can predict "
            "ŝ_(n+k) at once instead of acting on Q(s_n) until n ≥ k+2 (Algorithm 1 lines 10, 25).\n\n"
            + _table(("curve", "mean return, all episodes", "last 10 episodes", "first episode, steps"), rows)
            + f"\n\n{verdicts}.\n")
    if v.has("prefill"):
        c = v.f["prefill"]["curves"]
        rows = [(lb, _m(m["return_all"]), _m(m["return_last10"]), _m(m["first_episode_steps"]))
                for lb, m in c.items()]
        verdicts = "; ".join(f"{a}: random is {_compare(c[f'{a}, random']['return_all'], c[f'{a}, hold']['return_all'])} "
                             "in mean return" for a in ("dSARSA(λ)k", "dSARSA(λ)X"))
        parts.append(
            "### Prefill: hold vs random\n\n"
            f"![prefill]({rel}/prefill.png)\n\n"
            "Before the first command arrives (k steps each episode) the world either holds (ours) or "
            "applies seeded random actions, which the learner does not see.\n\n"
            + _table(("curve", "mean return, all episodes", "last 10 episodes", "first episode, steps"), rows)
            + f"\n\n{verdicts}.\n")
    if v.has("switch"):
        c = v.f["switch"]["curves"]
        at = next(iter(c.values()))["switch_at"]
        rows = [(lb, _m(m["steps_to_switch"]), f"{m['never_switched_runs']} of {m['steps_to_switch']['n'] + m['never_switched_runs']}",
                 _m(m["share_k2_after_switch"], 2), _m(m["reward_after_switch"], 2),
                 _m(m["constant_reward"], 2), _m(m["constant_share_true_k"], 3)) for lb, m in c.items()]
        parts.append(
            f"### Delay change 5 → 2 at step {at}, confidence window W\n\n"
            f"![switch]({rel}/switch.png)\n\n"
            "This ablation runs only on the cliff edge, which is one endless episode: there the episode "
            "and run confidence scopes are the same thing (t and T are never reset), so it covers the "
            "issue's \"either confidence scope\" in that one case only; on the maze the episode scope would "
            "reset the counts every episode and the question would differ.\n\n"
            f"dSARSA(λ)X (kmax 15) on the cliff edge with `--delay 5@0,2@{at}`, and the same learner with a "
            "constant delay 5 for the cost of forgetting. 'Steps to switch' counts the steps after the change "
            "until the choice is 2 on every later step (runs that never get there are counted apart).\n\n"
            + _table(("curve", "steps to switch", "runs never switched", "share of k=2 after the change",
                      "reward/step after the change", "constant delay: reward/step",
                      "constant delay: true k share"), rows)
            + "\n\n" + _switch_text(c) + "\n")
    return "\n".join(parts)


def _switch_text(c: dict) -> str:
    """What the switch table shows, per world, from its numbers."""
    out = []
    for world in dict.fromkeys(lb.split(",")[0] for lb in c):
        rows = {int(lb.split("W=")[1].split()[0]): m for lb, m in c.items() if lb.split(",")[0] == world}
        if 0 not in rows:
            continue
        base = rows[0]
        n = base["steps_to_switch"]["n"] + base["never_switched_runs"]
        wins = [w for w in sorted(rows) if w and rows[w]["never_switched_runs"] < base["never_switched_runs"]]
        cost = {w: rows[w]["constant_reward"]["mean"] - base["constant_reward"]["mean"] for w in sorted(rows) if w}
        out.append(
            f"{world}: with every prediction counted (W = 0, the paper) {base['never_switched_runs']} of {n} runs "
            f"never switch to k = 2 for good; "
            + (f"a window switches in more runs for W = {', '.join(map(str, wins))}"
               if wins else "no window switches in more runs")
            + "; with a constant delay the window changes the reward per step by "
            + ", ".join(f"{d:+.2f} (W = {w})" for w, d in cost.items()) + ".")
    return " ".join(out)


def render(summary: dict, rel: str) -> str:
    """The whole report, from a `dsarsa figures` summary; `rel` is the figure folder
    relative to the report."""
    v = _View(summary)
    rows = claims(summary)
    summary["claims"] = rows
    w = v.f.get("fig1", {}).get("world", {})
    max_steps = next((s["max_steps"] for s in summary["settings"] if s["max_steps"]), "n/a")
    cliff_steps = next((s["steps"] for s in summary["settings"] if s["steps"]), "n/a")
    horizons = " / ".join(f"{v.f[k]['horizon']} (Figure {k[3:]})" for k in ("fig4", "fig7", "fig11", "fig14")
                          if k in v.f) or "n/a"
    t = summary.get("timing", {})
    held = next((v.held(s["figure"], s["curve"]) for s in summary["settings"]
                 if s["algo"] == "dsarsa-k" and s["world"].startswith("wmaze")), 5)
    out = ["# Reproducing Saito, Narisawa & Shinohara (ICAART 2012), section 5", "",
           "Generated by `dsarsa figures` from its `summary.json`; every number below comes from it. "
           f"{summary['runs']} runs per curve, seeds {summary['seed']}..{summary['seed'] + summary['runs'] - 1} "
           "(run r of every curve uses seed + r). **A ± B is the mean ± sd over those runs** (the "
           "seed-to-seed spread); plots show the mean and the 25-75 percentile band.", "",
           f"Regenerate: `dsarsa figures --out docs/figures --report docs/REPRODUCTION.md --runs "
           f"{summary['runs']} --seed {summary['seed']}`.", "",
           f"Elapsed: {summary['elapsed_seconds']:.1f} s in all ({t.get('pool_seconds', 0):.1f} s for "
           f"{t.get('tasks', 0)} runs, {t.get('total_steps', 0):,} steps, on {summary['jobs']} processes); "
           "the machine was shared, so timings are noisy.", ""]
    if w and "cells" in w:
        out += ["## Readings", "", _READINGS.format(cells=w["cells"], rows=w["rows"], cols=w["cols"],
                                                    mean_dist=w["mean_steps_to_goal"],
                                                    max_dist=w["max_steps_to_goal"], max_steps=max_steps,
                                                    cliff_steps=cliff_steps, horizons=horizons,
                                                    held=held, warm=held + 2)]
    if rows:
        counts = {x: sum(r["verdict"] == x for r in rows) for x in VERDICTS}
        out += ["## Claims of section 5, side by side", "", RULES, "",
                ", ".join(f"{n} {x}" for x, n in counts.items()) + ".", "",
                "| # | figure | world | paper | ours | verdict | reason |", "|---|---|---|---|---|---|---|"]
        for i, r in enumerate(rows, 1):
            out.append(f"| {i} | {r['figure']} | {r['world']} | {r['paper']} | {r['ours']} | "
                       f"**{r['verdict']}** | {r['reason']} |")
        out.append("")
    out += ["## Figures", ""]
    for key, f in v.f.items():
        if f["kind"] in ("drawing", "episodes", "steps", "delay") and key.startswith("fig"):
            out += [f"### {f['title']}", "", f"![{key}]({rel}/{f['png']})", "",
                    f"Data: `{f['csv']}` beside the PNG (written by the command).", ""]
    abl = _ablations(v, rel)
    if abl:
        out += ["## Ablations the paper did not run", "", abl]
    if summary["settings"]:
        out += ["## Settings of every curve", "", _settings_table(summary), ""]
    return "\n".join(out) + "\n"
