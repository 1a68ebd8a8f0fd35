"""The reproduction report: the paper's section-5 claims beside our measured numbers, as
markdown.

Everything numeric is read from the `dsarsa figures` summary: curves are found by their
id or by their resolved settings, and every parameter the prose quotes (the true k, α,
γ, kmax, T, K1, h, slip, budgets) comes from those settings. Only the paper's statements
are typed in, and the verdicts come from `rules`. Where a reason explains a number without
having measured the explanation, it says "Hypothesis (not measured)".
"""

from __future__ import annotations

from collections.abc import Sequence

from dsarsa.common.config import KMAX_ALGOS, DelayDistribution, parse_delay
from dsarsa.common.provenance import describe
from dsarsa.deploy.repro import rules
from dsarsa.deploy.repro.rules import PAPER_BAND, PAPER_FIRST_EPISODE, PAPER_SETTLE_STEPS, as_good
from dsarsa.deploy.repro.specs import (
    ALGO_NAMES,
    RANDOM_ABLATIONS,
    RANDOM_DELAYS,
    WORLD_NAMES,
    WORLD_SHORT,
    initial_delay,
    random_key,
    switch_id,
)

#: Per world, the paper's figures: comparison, true and wrong k, predicted delay.
_WORLDS = (("fig2", "fig3", "fig4"), ("fig5", "fig6", "fig7"), ("fig9", "fig10", "fig11"), ("fig12", "fig13", "fig14"))


def _m(st: dict | None, nd: int = 1) -> str:
    if not st or st.get("mean") is None:
        return "n/a"
    return f"{st['mean']:.{nd}f} ± {st['sd']:.{nd}f}"


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.0%}"


def _policy(policy: str) -> str:
    """A resolved policy in prose: greedy, softmax β = 0.1, ε-greedy ε = 0.1."""
    name, _, p = policy.partition(":")
    return {"softmax": f"softmax β = {p}", "egreedy": f"ε-greedy ε = {p}"}.get(name, name)


def _learns_by(policy: str) -> str:
    """How dSARSA(λ)k learns its values under a policy, in the MBS+R-max hypothesis."""
    if policy == "greedy":
        return "greedy Sarsa(λ) step by step."
    return f"Sarsa(λ) under its {policy.partition(':')[0]} policy, which keeps exploring."


class _View:
    """The summary by figure and curve id, with each curve's resolved settings."""

    def __init__(self, summary: dict):
        self.s = summary
        self.f = summary["figures"]
        self.d = summary.get("diagnostics", {})
        self._settings = {(st["figure"], st["id"]): st for st in summary["settings"]}

    def has(self, *keys: str) -> bool:
        return all(k in self.f for k in keys)

    def c(self, fig: str, cid: str) -> dict:
        return self.f[fig]["curves"][cid]

    def ids(self, fig: str) -> list[str]:
        return list(self.f[fig]["curves"]) if fig in self.f else []

    def label(self, fig: str, cid: str) -> str:
        return self.c(fig, cid)["label"]

    def metric(self, fig: str) -> str:
        return "return_all" if self.f[fig]["kind"] == "episodes" else "reward_all"

    def setting(self, fig: str, cid: str) -> dict:
        return self._settings[(fig, cid)]

    def find(self, fig: str, **match) -> str | None:
        """The first curve of `fig` whose settings have every value in `match`."""
        return next(
            (cid for cid in self.ids(fig) if all(self.setting(fig, cid)[k] == v for k, v in match.items())), None
        )

    def true_k(self, fig: str, cid: str) -> int:
        """The delay the world applies from step 0: the curve's true k."""
        return initial_delay(self.setting(fig, cid)["delay"])

    def held(self, fig: str, cid: str) -> int:
        """Steps of each episode the hold prefill makes unavoidable: the initial true delay."""
        st = self.setting(fig, cid)
        return self.true_k(fig, cid) if st["prefill"] == "hold" else 0

    def by(self, fig: str, key: str) -> dict:
        """{setting `key`: curve id} over a figure's curves, sorted by the setting."""
        return dict(sorted((self.setting(fig, cid)[key], cid) for cid in self.ids(fig)))

    def first(self, key: str, default="n/a", **match):
        """Setting `key` of the first curve of any figure whose settings match."""
        return next((st[key] for st in self.s["settings"] if all(st[k] == v for k, v in match.items())), default)


def _roles(v: _View, fig: str) -> dict:
    """The curves of a comparison figure by their part in the claims."""
    return {
        "ideal": "sarsa-no-delay",
        "sarsa": "sarsa",
        "mbs": "mbs-rmax",
        "k": "dsarsa-k",
        "x": "dsarsa-x",
        "dsarsa": [cid for cid in v.ids(fig) if v.setting(fig, cid)["algo"] == "dsarsa"],
    }


def _early(v: _View, cmp_: str) -> dict | None:
    """The early-predict ablation's dSARSA(λ)k curve on a comparison figure's world."""
    cid = v.find("early", algo="dsarsa-k", early_predict=True, world=v.setting(cmp_, "dsarsa-k")["world"])
    return None if cid is None else v.c("early", cid)


def _ideal_reason(
    v: _View,
    cmp_: str,
    name: str,
    k: dict,
    ref: dict,
    ideal_c: dict,
    held: int,
    order: bool,
    verdict: str,
    hold_opt: float | None,
) -> str:
    maze = v.f[cmp_]["kind"] == "episodes"
    gap, tol = ref["mean"] - k["mean"], rules.tolerance(k, ref)
    if verdict == "reproduced":
        return "dSARSA(λ)k is within the rule of the reference; Sarsa(λ) and dSARSA(λ) are not."
    if not order:
        return "The ordering does not hold: see the numbers."
    head = f"Measured: the ordering holds, but dSARSA(λ)k is {gap:.2f} below the reference (rule's tolerance {tol:.2f})"
    noisy_reason = (
        "Hypothesis (not measured): with noise each of the k pending actions may slip, "
        "so the predicted state ŝ_(n+k) is often wrong."
    )
    if not maze:
        return head + (". " + noisy_reason if "noisy" in name else ".")
    ks = v.setting(cmp_, "dsarsa-k")
    warm = ks["k"] + 2
    parts = [head + f", {gap / warm:.1f}× the k+2 = {warm} warm-up steps of an episode."]
    e = _early(v, cmp_)
    if e is not None:
        ref10 = rules.shift(ideal_c["return_last10"], -held)
        all_ok, last_ok = as_good(e["return_all"], ref), as_good(e["return_last10"], ref10)
        same = rules.compare(e["return_all"], k) == "the same within the rule"
        parts.append(
            f"With --early-predict (ablation) dSARSA(λ)k gets {_m(e['return_all'])} over all episodes "
            f"({'within' if all_ok else 'outside'} the tolerance; "
            f"{'the same as without, within the rule' if same else 'different from ' + _m(k) + ' without'}) "
            f"and {_m(e['return_last10'], 2)} over the last 10 ({'within' if last_ok else 'outside'} the rule "
            f"of the reference's last 10 minus {held}, {ref10['mean']:.2f}"
            + (
                f"; hold optimum {-(hold_opt + held):.2f} = {held} held steps + mean shortest path {hold_opt:.2f}"
                if hold_opt is not None and "noisy" not in name
                else ""
            )
            + ")."
        )
        if same:
            parts.append("So the warm-up does not explain this gap. " + noisy_reason)
    d = v.d.get(f"warmup_{cmp_}")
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
            f"longest {ep['longest_last10']}."
        )
        if rules.counterfactual_explains(p, g):
            parts.append(
                f"So, by this counterfactual: those Sarsa targets (Algorithm 1 line 18 reads Q(s_(n−1), a_(n−k−1)) "
                f"with a misdirected action) cause the long tail and "
                f"{g['return_all']['mean'] - p['return_all']['mean']:.1f} "
                f"of the {gap:.1f}; the warm-up actions themselves cost the remaining median "
                f"{g['excess_last10_median']:.0f} steps per late episode, which early predict removes. "
                f"Hypothesis (not traced step by step): with α = {ks['alpha']:g} one such target overwrites a good "
                f"pair's value, and {ks['policy'].partition(':')[0]} Sarsa(λ) (γ = {ks['gamma']:g}, so values of "
                "nearby states differ little) then prefers a worse action and can cycle until the cycle's values fall."
            )
        else:
            parts.append(
                "Hypothesis (not supported by the counterfactual above): the misdirected warm-up "
                "actions as Sarsa targets cause the gap."
            )
    return " ".join(parts)


def _comparison_claims(v: _View, cmp_: str, wrong: str, delay: str, hold_opt: float | None) -> list[dict]:
    out: list[dict] = []
    R, met = _roles(v, cmp_), v.metric(cmp_)
    maze = v.f[cmp_]["kind"] == "episodes"
    ks = v.setting(cmp_, R["k"])
    name = WORLD_NAMES[ks["world"]]
    true_k = v.true_k(cmp_, R["k"])
    what = (
        f"mean return over the {ks['episodes']} episodes"
        if maze
        else f"mean reward per step over the {ks['steps']} steps"
    )
    kc, ideal_c = v.c(cmp_, R["k"]), v.c(cmp_, R["ideal"])
    ideal, k = ideal_c[met], kc[met]
    held = v.held(cmp_, R["k"]) if maze else 0
    ref = rules.shift(ideal, -held)  # the hold prefill: k steps of every maze episode are lost
    base = {cid: v.c(cmp_, cid)[met] for cid in [R["sarsa"], *R["dsarsa"]]}
    verdict = rules.ideal_verdict(k, ref, list(base.values()))
    order = rules.ordering_holds(k, list(base.values()))
    ours = (
        f"{what}: Sarsa(λ) no delay {_m(ideal)}"
        + (f" (minus the {held} held steps: {ref['mean']:.1f})" if held else "")
        + f"; dSARSA(λ)k {_m(k)}; "
        + "; ".join(f"{v.label(cmp_, cid)} {_m(st)}" for cid, st in base.items())
    )
    out.append(
        dict(
            id=f"{cmp_}-ideal",
            figure=cmp_,
            world=name,
            paper="dSARSA(λ)k with the true k is as good as Sarsa(λ) with no delay, "
            "while dSARSA(λ) and Sarsa(λ) are not (5.1.1; 5.2: same tendency).",
            ours=ours,
            verdict=verdict,
            reason=_ideal_reason(v, cmp_, name, k, ref, ideal_c, held, order, verdict, hold_opt),
        )
    )

    if v.has(wrong):
        by_k = v.by(wrong, "k")
        W = {kk: v.c(wrong, cid) for kk, cid in by_k.items()}
        wk = v.true_k(wrong, next(iter(by_k.values())))
        worse = rules.wrong_k_worse({kk: m[met] for kk, m in W.items()}, wk)
        ours = "; ".join(f"k={kk} {_m(W[kk][met])}" for kk in W) + f" ({what})"
        if maze:
            ours += "; episodes cut at the cap: " + ", ".join(f"k={kk} {W[kk]['truncated_episodes']}" for kk in W)
        close = [kk for kk, w in worse.items() if not w]
        reason = (
            f"{'Both' if len(worse) == 2 else 'All'} wrong delays are worse than k = {wk} beyond the rule's tolerance."
            if not close
            else f"Measured: k = {' and '.join(map(str, close))} is within the rule of k = {wk} here. "
            "Not investigated further."
        )
        out.append(
            dict(
                id=f"{wrong}-wrongk",
                figure=wrong,
                world=name,
                paper=f"dSARSA(λ)k with a wrong k ({', '.join(map(str, worse))}) converges very "
                f"slowly compared to the true k = {wk} (5.1.1).",
                ours=ours,
                verdict=rules.wrong_k_verdict({kk: m[met] for kk, m in W.items()}, wk),
                reason=reason,
            )
        )

    x = v.c(cmp_, R["x"])
    kmax = v.setting(cmp_, R["x"])["kmax"]
    ok = as_good(x[met], k)
    extra = ""
    ok10 = None
    if maze:
        ok10 = as_good(x["return_last10"], kc["return_last10"])
        extra = f"; last 10 episodes: dSARSA(λ)X {_m(x['return_last10'])}, dSARSA(λ)k {_m(kc['return_last10'])}"
        verdict = rules.x_verdict(x[met], k, x["return_last10"], kc["return_last10"])
    else:
        verdict = rules.x_verdict(x[met], k)
    share = x["true_k_share"]["mean"]
    tie_id = v.find(delay, kmax=kmax)
    ties = v.d.get(f"ties_{delay}", {}).get(tie_id)
    tie_txt = (
        f" Of its other choices after warm-up, {_pct(ties['all_tie_share'])} "
        f"({ties['all_ties']} of {ties['all_wrong_choices']}, all runs) were exact confidence ties "
        f"with slave {true_k} broken at random; the rest were slaves with a higher confidence."
        if ties
        else ""
    )
    if verdict == "reproduced":
        reason = (
            f"Measured: the master chooses slave {true_k} on {share:.0%} of the steps after warm-up, and "
            "the return is within the rule of dSARSA(λ)k." + tie_txt
        )
    else:
        facts = [f"over all {'episodes' if maze else 'steps'}: {'within' if ok else 'outside'} the rule"]
        if ok10 is not None:
            facts.append(f"last 10 episodes: {'within' if ok10 else 'outside'} the rule")
        reason = (
            f"Measured: dSARSA(λ)X against dSARSA(λ)k, {'; '.join(facts)}. The master chooses "
            f"slave {true_k} on {share:.0%} of the steps after warm-up."
            + tie_txt
            + (
                " Under the episode scope the confidences restart every episode (see the scope ablation)."
                if maze
                else ""
            )
        )
    out.append(
        dict(
            id=f"{cmp_}-x",
            figure=cmp_,
            world=name,
            paper=f"dSARSA(λ)X (kmax={kmax}) learns as quickly as dSARSA(λ)k with the true k.",
            ours=f"{what}: dSARSA(λ)X {_m(x[met])}, dSARSA(λ)k {_m(k)}{extra}; "
            f"true k chosen on {_m(x['true_k_share'], 2)} of the steps (warm-up left out)",
            verdict=verdict,
            reason=reason,
        )
    )

    mbs = v.c(cmp_, R["mbs"])[met]
    verdict = rules.mbs_verdict(mbs, k)
    gates = (
        f"gates: MBS+R-max ≥ dSARSA(λ)k − {rules.tolerance(mbs, k):.2f} "
        f"{'yes' if as_good(mbs, k) else 'no'}; dSARSA(λ)k ≥ MBS+R-max − {rules.tolerance(k, mbs):.2f} "
        f"{'yes' if as_good(k, mbs) else 'no'}"
    )
    if verdict == "reproduced":
        reason = "Equal within the rule."
    elif verdict == "not":
        reason = "Measured: MBS+R-max is worse than dSARSA(λ)k beyond the rule's tolerance."
    else:
        ideal_ok = as_good(ideal, mbs)
        parts = [
            f"Measured: MBS+R-max is better beyond the rule's tolerance; Sarsa(λ) with no delay "
            f"({_m(ideal)}) is {'as good as' if ideal_ok else 'also below'} MBS+R-max."
        ]
        e = _early(v, cmp_) if maze else None
        if e is not None:
            closes = as_good(e["return_all"], mbs)
            same = rules.compare(e["return_all"], k) == "the same within the rule"
            parts.append(
                f"With --early-predict dSARSA(λ)k gets {_m(e['return_all'])}, "
                + (
                    "as good as MBS+R-max: the warm-up explains the gap."
                    if closes
                    else "the same as without within the rule: the warm-up does not explain the gap."
                    if same
                    else "better than without but still below MBS+R-max: the warm-up explains part of the gap."
                )
            )
        parts.append(
            "Hypothesis (not measured): MBS+R-max plans with the model it has after K1 visits per "
            f"pair (T = {v.setting(cmp_, R['mbs'])['rmax_t']} value-iteration steps), while dSARSA(λ)k "
            "learns values by " + _learns_by(ks["policy"])
        )
        reason = " ".join(parts)
    out.append(
        dict(
            id=f"{cmp_}-mbs",
            figure=cmp_,
            world=name,
            paper='MBS+R-max is as good as dSARSA(λ)k (5.1.1, 6: "dSARSA(λ)k performs as '
            'accurate as MBS+R-max"); not run on the cliff by the paper.',
            ours=f"{what}: MBS+R-max {_m(mbs)}, dSARSA(λ)k {_m(k)}; {gates}",
            verdict=verdict,
            reason=reason,
        )
    )

    if v.has(delay):
        out += _delay_claims(v, cmp_, delay, name, maze)
    return out


def _known_delay_claim(v: _View) -> dict:
    """Figure 5: with a known delay dSARSA(λ)k beats the others, all below no delay."""
    R, met = _roles(v, "fig5"), "return_all"
    k = v.c("fig5", R["k"])[met]
    ideal = v.c("fig5", R["ideal"])[met]
    others = {v.label("fig5", cid): v.c("fig5", cid)[met] for cid in [R["sarsa"], *R["dsarsa"], R["mbs"]]}
    beats = rules.known_delay_beats(k, others)
    above = rules.at_or_above(ideal, {**others, "dSARSA(λ)k": k})
    won = [lb for lb, b in beats.items() if b]
    lost = [lb for lb, b in beats.items() if not b]
    reason = (
        f"Measured: dSARSA(λ)k is better, beyond the rule's tolerance, than {', '.join(won) or 'none'}"
        + (f"; not than {', '.join(lost)}" if lost else "")
        + (
            f". As good as or above Sarsa(λ) with no delay, within the rule: {', '.join(above)}."
            if above
            else ". All stay below Sarsa(λ) with no delay."
        )
    )
    return dict(
        id="fig5-known",
        figure="fig5",
        world=WORLD_NAMES[v.setting("fig5", R["k"])["world"]],
        paper="With known delay, dSARSA(λ)k is more efficient than the other algorithms; "
        "all stay below Sarsa(λ) with no delay (5.1.2).",
        ours=f"mean return over the {v.setting('fig5', R['k'])['episodes']} episodes: dSARSA(λ)k {_m(k)}; "
        + "; ".join(f"{lb} {_m(st)}" for lb, st in others.items())
        + f"; no delay {_m(ideal)}; gates: dSARSA(λ)k better than each other, beyond the "
        + "tolerance: "
        + ", ".join(f"{lb} {'yes' if b else 'no'}" for lb, b in beats.items())
        + f"; all below no delay: {'no' if above else 'yes'}",
        verdict=rules.known_delay_verdict(k, others, ideal),
        reason=reason,
    )


def _timing_claim(v: _View, t: dict) -> dict:
    """The paper could not run MBS+R-max on the cliff: one run of each, timed alone."""
    mbs_s, k_s = t["mbs-rmax"]["seconds"], t["dsarsa-k"]["seconds"]
    ratio = mbs_s / k_s if mbs_s and k_s else None
    h = v.setting("fig9", "mbs-rmax")["h"]
    return dict(
        id="fig9-mbs-time",
        figure="fig9",
        world=WORLD_NAMES[v.setting("fig9", "mbs-rmax")["world"]],
        paper='MBS+R-max "was very slow so that it could not be executed for cliff edge problem" (5).',
        ours="one run of " + f"{v.s['timing']['cliff_steps_per_run']} steps, alone in one "
        "process: " + "; ".join(f"{x['label']} {x['seconds']:.2f} s" for x in t.values()),
        verdict=rules.slow_verdict(ratio),
        reason=(
            f"Measured: one MBS+R-max run takes {ratio:.2f}× the time of a dSARSA(λ)k run "
            f"(rule: very slow at ≥ {rules.SLOW_RATIO:g}×). "
            if ratio is not None
            else ""
        )
        + f"Our MBS+R-max plans over the {h} undelayed states only (the delayed actions are "
        "simulated, not added to the state) and replans only when a pair becomes known; the "
        "paper does not describe its implementation, so why it was slow there is not known.",
    )


def claims(summary: dict) -> list[dict]:
    """Every checked claim: the paper's statement, our numbers, a verdict and the reason."""
    v = _View(summary)
    out: list[dict] = []
    hold_opt = v.f.get("fig1", {}).get("world", {}).get("mean_steps_to_goal")
    for cmp_, wrong, delay in _WORLDS:
        if v.has(cmp_):
            out += _comparison_claims(v, cmp_, wrong, delay, hold_opt)
    if v.has("fig5"):
        out.append(_known_delay_claim(v))
    t = summary.get("timing", {}).get("cliff_one_run_seconds")
    if t:
        out.append(_timing_claim(v, t))
    return out


def _delay_claims(v: _View, cmp_: str, delay: str, name: str, maze: bool) -> list[dict]:
    D = v.f[delay]
    by_kmax = v.by(delay, "kmax")
    kmaxes = list(by_kmax)
    curves = {m_: D["curves"][cid] for m_, cid in by_kmax.items()}
    true_k = v.true_k(delay, by_kmax[kmaxes[0]])
    ordered = " / ".join(map(str, kmaxes))
    settle = D.get("mean_curve_settle", {})
    ties = v.d.get(f"ties_{delay}", {})
    tt = [ties.get(by_kmax[m_]) for m_ in kmaxes] if ties else []
    tie_line = ""
    if tt and all(tt):
        tie_line = (
            f"share of the wrong choices after warm-up that were exact confidence ties with slave {true_k} "
            f"(kmax {ordered}; re-run with the core objects): all episodes "
            + " / ".join(_pct(t_["all_tie_share"]) for t_ in tt)
            + f", first {tt[0]['early_episodes']} episodes "
            + " / ".join(_pct(t_["early_tie_share"]) for t_ in tt)
        )
    world = v.setting(delay, by_kmax[kmaxes[0]])["world"]
    run_id = v.find("scope", world=world, confidence_scope="run")
    ep_id = v.find("scope", world=world, confidence_scope="episode")
    scope_txt = ""
    if run_id and ep_id:
        run_c, ep_c = v.c("scope", run_id), v.c("scope", ep_id)
        scope_txt = (
            f" With the run scope (ablation, kmax {v.setting('scope', run_id)['kmax']}) the "
            f"true k share after warm-up is {_m(run_c['true_k_share'], 2)}, against "
            f"{_m(ep_c['true_k_share'], 2)} with the episode scope."
        )

    def tie_reason() -> str:
        if not tt or not all(tt):
            return " The wrong choices were not broken down into ties (diagnostic not run)."

        def most(key: str) -> str:
            return {
                "ties": f"most are exact confidence ties with slave {true_k} that the master's random "
                "tie-break gave to another slave",
                "not ties": f"most are not ties: another slave had a strictly higher confidence than slave {true_k}",
                "half": "ties are about half",
            }[rules.tie_majority([t_[key] for t_ in tt])]

        return (
            f" Measured, of the wrong choices after warm-up: over all episodes {most('all_tie_share')}; "
            f"in the first {tt[0]['early_episodes']} episodes {most('early_tie_share')}."
        )

    shares = " / ".join(_m(curves[m_]["true_k_share"], 2) for m_ in kmaxes)
    if maze and cmp_ == "fig2":
        verdicts = rules.first_episode_verdicts({m_: curves[m_]["first_episode_steps"] for m_ in PAPER_FIRST_EPISODE})
        rows = [(m_, curves[m_]["first_episode_steps"], vv) for m_, vv in verdicts.items()]
        inc = [str(m_) for m_, _, vv in rows if vv == "inconclusive"]
        far = [str(m_) for m_, _, vv in rows if vv == "not"]
        near = [str(m_) for m_, _, vv in rows if vv == "reproduced"]
        bits = []
        if inc:
            bits.append(
                f"kmax {', '.join(inc)}: the spread over runs is at least the mean, so the comparison is inconclusive"
            )
        if far:
            bits.append(f"kmax {', '.join(far)}: our mean is outside the paper's ±{PAPER_BAND:.0%}")
        if near:
            bits.append(f"kmax {', '.join(near)}: within ±{PAPER_BAND:.0%}")
        out = [
            dict(
                id="fig4-first",
                figure=delay,
                world=name,
                paper="dSARSA(λ)X's first episode takes "
                + " / ".join(f"{x:.1f}" for x in PAPER_FIRST_EPISODE.values())
                + " steps for kmax "
                + " / ".join(map(str, PAPER_FIRST_EPISODE))
                + " (5.1.1).",
                ours="; ".join(
                    f"kmax {m_}: {_m(st)} ({'inconclusive (spread ≥ mean)' if vv == 'inconclusive' else vv})"
                    for m_, st, vv in rows
                ),
                verdict=rules.combine(list(verdicts.values())),
                reason="Measured: " + "; ".join(bits) + ". The first episode is an untrained greedy "
                "walk from a random start, and our W-maze is a reconstruction (Readings), so "
                "absolute lengths need not agree.",
            )
        ]
        at = [settle.get(by_kmax[m_]) for m_ in kmaxes]
        ep1 = [curves[m_]["settled_within_episode1_runs"] for m_ in kmaxes]
        late = [str(m_) for m_, s_ in zip(kmaxes, at) if s_ is None or s_ > PAPER_SETTLE_STEPS]
        out.append(
            dict(
                id="fig4-settle",
                figure=delay,
                world=name,
                paper=f"The predicted delay converges to {true_k} before {PAPER_SETTLE_STEPS} steps for "
                f"kmax {', '.join(map(str, kmaxes))}, so the estimate is done before the first "
                "episode ends (5.1.1).",
                ours=f"mean curve within {D['settle_tol']:g} of {true_k} from step (kmax {ordered}): "
                + " / ".join("never" if s_ is None else str(s_) for s_ in at)
                + f" (plot horizon {D['horizon']}); runs whose choice is {true_k} on every "
                "step after warm-up to the end of episode 1: "
                + " / ".join(f"{n_} of {curves[m_]['runs']}" for n_, m_ in zip(ep1, kmaxes))
                + "; true k share after warm-up: "
                + shares
                + (f"; {tie_line}" if tie_line else ""),
                verdict=rules.settle_verdict(at, ep1),
                reason=(
                    f"Measured: the mean curve settles after step {PAPER_SETTLE_STEPS} for kmax {', '.join(late)}. "
                    if late
                    else ""
                )
                + "Under the paper's episode scope every episode restarts the estimate."
                + tie_reason()
                + scope_txt,
            )
        )
        return out
    if maze:
        c0 = curves[kmaxes[0]]
        early, last, runs = c0["early_episodes"], c0["settle_episodes"], c0["runs"]
        settled = [curves[m_]["settled_in_early_episodes"] for m_ in kmaxes]
        scope = ""
        if run_id:
            sc = v.c("scope", run_id)
            scope = (
                f"; with the run scope (kmax {v.setting('scope', run_id)['kmax']}): "
                f"{sc['settled_in_early_episodes']} of {sc['runs']} runs, true k share "
                f"{_m(sc['true_k_share'], 2)}"
            )
        slip = v.setting(delay, by_kmax[kmaxes[0]])["slip"]
        return [
            dict(
                id=f"{delay}-settle",
                figure=delay,
                world=name,
                paper="In the noisy W-maze the estimate is finished before the first three episodes end (5.1.2).",
                ours=f"runs whose choice is {true_k} on every step after warm-up from before the end "
                f"of episode {early} through episode {last} (kmax {ordered}): "
                + " / ".join(f"{n_} of {runs}" for n_ in settled)
                + "; true k share after warm-up: "
                + shares
                + scope
                + (f"; {tie_line}" if tie_line else ""),
                verdict=rules.early_settle_verdict(settled, runs),
                reason=f"Rule: reproduced if at least {rules.SETTLED_RUNS:.0%} of the runs settle for good "
                f"before episode {early} ends. The estimate is restarted every episode (episode scope)."
                + tie_reason()
                + scope_txt
                + f" Hypothesis (not measured): with slip {slip:g} slave {true_k}'s own predictions "
                "miss, so another slave can lead it for a while.",
            )
        ]
    kc = v.c(cmp_, "dsarsa-k")
    steps = kc["total_steps"] / max(kc["runs"], 1)
    sts = [curves[m_]["settle_step"] for m_ in kmaxes]
    return [
        dict(
            id=f"{delay}-settle",
            figure=delay,
            world=name,
            paper="For unknown k, dSARSA(λ)X converges to the real value quickly (5.2.1, 5.2.2).",
            ours=f"step after which the choice is {true_k} for the rest of the run (kmax {ordered}): "
            + " / ".join(_m(st) for st in sts)
            + f" of {steps:.0f}; true k share: "
            + shares,
            verdict=rules.quick_verdict(sts, [curves[m_]["settle_unsettled_runs"] for m_ in kmaxes], steps),
            reason=f"Rule: settled for good within {rules.QUICK_SHARE:.0%} of the run in every run. "
            "The cliff is one endless episode, so the confidence is never reset.",
        )
    ]


_READINGS = """\
Where the paper is silent or ambiguous, we took these readings (all are settings or documented
choices in the code, none is hidden):

* **W-maze layout.** Figure 1 cannot be recovered from the paper. We use our reconstruction
  `envsvc/data/wmaze.txt` ({cells} free cells on a {rows}x{cols} grid; mean shortest path
  from a uniform start {mean_dist:.2f} steps, longest {max_dist}). Starts are uniform over the
  free non-goal cells. Absolute episode lengths therefore differ from the paper's.
* **h = {h}** cliff states; the reward is +i for the state *after* the step.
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
  actions (our reading of footnote 1). Its policy is {dsarsa_maze} on the noiseless maze,
  {dsarsa_noisy} on the noisy maze (5.1.2: "greedy for all"), and the world's softmax on the cliff (the
  paper names none).
* **MBS+R-max**: R_max = 0 on the maze (the value at the goal; every step costs -1) and h on the
  cliff; the discount is the world's γ ({gamma_maze} maze, {gamma_cliff} cliff); T = {rmax_t} \
value-iteration steps; K1 = {k1}
  noiseless, {k1_noisy} noisy; a pair's model is its first K1 outcomes. It is compared with
  dSARSA(λ)k on equal terms: its policy is {mbs_policy} (R-max explores by optimism; the config
  records it, and `--policy`, `--alpha` and `--lam` are refused for it); like dSARSA(λ)k it learns
  its model from (s_(n−1), a_(n−k−1), s_n) only from n = k+2 on (Algorithm 1 line 10) and acts on
  s_n until then (line 25), rolling the model through the k pending actions from n = k+2;
  `--early-predict` makes it roll out from step 0, as it does dSARSA(λ)k. So it never rolls
  through an action it has not sent, and `--prefill random` needs no special case.
* **Noise**: the action is replaced by one of the other actions uniformly ({slip_maze} maze, so {each_maze} each;
  {slip_cliff} cliff, so {each_cliff} each). A hold never slips.
* **Budgets**: a maze episode is cut at {max_steps} steps (counted as a return of -{max_steps});
  no per-figure cap was needed (the whole set fits the time target). The cliff is one endless
  episode of {cliff_steps} steps.
* **Figures 4, 7, 11, 14**: x is the step counted over episodes; we plot the first {horizons}
  steps; "warm-up" means the first k+2 = {warm} steps of each episode, where slave {true_k} has
  made no prediction yet and cannot be chosen on merit.
"""


def _readings(v: _View) -> str:
    """The readings, every parameter from the settings of the curves that ran ('n/a' if none did)."""
    maze, cliff = v.f["fig1"]["world"], v.f.get("fig8", {}).get("world", {})

    def g(x) -> str:
        return "n/a" if x == "n/a" else f"{x:g}"

    def each(world: str, actions) -> str:
        slip = v.first("slip", world=world)
        return "n/a" if slip == "n/a" or not actions else f"{slip / (actions - 1):g}"

    delay_fig = next((key for key in ("fig4", "fig7", "fig11", "fig14") if key in v.f), None)
    true_k = "n/a" if delay_fig is None else v.true_k(delay_fig, v.ids(delay_fig)[0])
    held = v.first("delay", algo="dsarsa-k", world="wmaze", prefill="hold")
    dsarsa_maze, dsarsa_noisy = (v.first("policy", algo="dsarsa", world=w) for w in ("wmaze", "wmaze-noisy"))
    return _READINGS.format(
        cells=maze["cells"],
        rows=maze["rows"],
        cols=maze["cols"],
        mean_dist=maze["mean_steps_to_goal"],
        max_dist=maze["max_steps_to_goal"],
        h=cliff.get("h", v.first("h", world="cliff")),
        held="n/a" if held == "n/a" else initial_delay(held),
        dsarsa_maze="n/a" if dsarsa_maze == "n/a" else _policy(dsarsa_maze),
        dsarsa_noisy="n/a" if dsarsa_noisy == "n/a" else _policy(dsarsa_noisy),
        gamma_maze=g(v.first("gamma", algo="mbs-rmax", world="wmaze")),
        gamma_cliff=g(v.first("gamma", algo="mbs-rmax", world="cliff")),
        rmax_t=v.first("rmax_t", algo="mbs-rmax"),
        mbs_policy=v.first("policy", algo="mbs-rmax"),
        k1=v.first("rmax_k1", algo="mbs-rmax", world="wmaze"),
        k1_noisy=v.first("rmax_k1", algo="mbs-rmax", world="wmaze-noisy"),
        slip_maze=g(v.first("slip", world="wmaze-noisy")),
        each_maze=each("wmaze-noisy", maze.get("actions")),
        slip_cliff=g(v.first("slip", world="cliff-noisy")),
        each_cliff=each("cliff-noisy", cliff.get("actions")),
        max_steps=next((s["max_steps"] for s in v.s["settings"] if s["max_steps"]), "n/a"),
        cliff_steps=next((s["steps"] for s in v.s["settings"] if s["steps"]), "n/a"),
        horizons=" / ".join(
            f"{v.f[k]['horizon']} (Figure {k[3:]})" for k in ("fig4", "fig7", "fig11", "fig14") if k in v.f
        )
        or "n/a",
        warm="n/a" if isinstance(true_k, str) else true_k + 2,
        true_k=true_k,
    )


def _settings_table(summary: dict) -> str:
    head = (
        "| figure | curve | world | delay | algo | k / kmax | α | γ | λ | policy | T, K1 | "
        "episodes / steps | max steps | runs | extras |"
    )
    lines = [head, "|" + "---|" * 15]
    for s in summary["settings"]:
        kk = f"kmax {s['kmax']}" if s["algo"] in KMAX_ALGOS else f"k {s['k']}"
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
        if s.get("ack"):
            extras.append("acks")
        a, g, lam = ("" if s[x] is None else f"{s[x]:g}" for x in ("alpha", "gamma", "lam"))  # None: not used
        lines.append(
            f"| {s['figure']} | {s['label']} | {s['world']} (slip {s['slip']:g}) | {s['delay']} | "
            f"{s['algo']} | {kk} | {a} | {g} | {lam} | {s['policy']} | "
            f"{tk} | {budget} | {s['max_steps'] or ''} | {s['runs']} | {', '.join(extras)} |"
        )
    return "\n".join(lines)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _worlds(v: _View, fig: str) -> list[str]:
    """The worlds of a figure's curves, in the order they first appear."""
    return list(dict.fromkeys(v.setting(fig, cid)["world"] for cid in v.ids(fig)))


def _scope(v: _View, rel: str) -> str:
    c = v.f["scope"]["curves"]
    rows = [
        (
            m["label"],
            _m(m["true_k_share"], 2),
            _m(m["settle_step"]),
            str(m["settle_unsettled_runs"]),
            _m(m["return_all"]),
            _m(m["return_last10"]),
        )
        for m in c.values()
    ]
    pairs = [
        (
            w,
            c[v.find("scope", world=w, confidence_scope="run")],
            c[v.find("scope", world=w, confidence_scope="episode")],
        )
        for w in _worlds(v, "scope")
    ]
    verdicts = "; ".join(
        f"{WORLD_NAMES[w]}: the run scope is {rules.compare(run['return_all'], ep['return_all'])} in mean return, "
        f"and settles at step {_m(run['settle_step'])} instead of {_m(ep['settle_step'])}"
        for w, run, ep in pairs
    )
    first = next(iter(c.values()))
    return (
        "### Confidence scope: episode (paper) vs run\n\n"
        f"![scope]({rel}/scope.png)\n\n"
        "dSARSA(λ)X with each slave's t and T kept for the whole run instead of reset every episode. "
        f"'Settled' is the first step after which the choice is {first['true_k']} on every step (leaving out "
        f"each episode's k+2 warm-up steps) to the {first['settle_limit']}.\n\n"
        + _table(
            (
                "curve",
                "true k share after warm-up",
                "settled at step",
                "runs never settled",
                "mean return, all episodes",
                "last 10 episodes",
            ),
            rows,
        )
        + f"\n\n{verdicts}. Keeping the evidence across episodes ends the per-episode re-estimation; "
        "what it does to the return is in the table.\n"
    )


EPISODE_COLUMNS = ("curve", "mean return, all episodes", "last 10 episodes", "first episode, steps")


def _episode_rows(curves: dict) -> list[tuple]:
    """One table row per maze curve: its label and its episode metrics."""
    return [
        (m["label"], _m(m["return_all"]), _m(m["return_last10"]), _m(m["first_episode_steps"])) for m in curves.values()
    ]


def _early_predict(v: _View, rel: str) -> str:
    c = v.f["early"]["curves"]
    rows = _episode_rows(c)
    pairs = []
    for cid in v.ids("early"):
        s = v.setting("early", cid)
        off = v.find("early", algo=s["algo"], world=s["world"], early_predict=False)
        if s["early_predict"] and off is not None:
            pairs.append((c[cid], c[off], f"{WORLD_NAMES[s['world']]}, {ALGO_NAMES[s['algo']]}"))
    verdicts = "; ".join(
        f"{name}: early predict is {rules.compare(a['return_all'], b['return_all'])} in "
        f"mean return and {rules.compare(a['return_last10'], b['return_last10'])} over "
        "the last 10 episodes"
        for a, b, name in pairs
    )
    return (
        "### --early-predict off (paper) vs on\n\n"
        f"![early]({rel}/early.png)\n\n"
        "With the hold prefill the pending actions are known from step 0, so a slave can predict "
        "ŝ_(n+k) at once instead of acting on Q(s_n) until n ≥ k+2 (Algorithm 1 lines 10, 25).\n\n"
        + _table(EPISODE_COLUMNS, rows)
        + f"\n\n{verdicts}.\n"
    )


def _prefill(v: _View, rel: str) -> str:
    c = v.f["prefill"]["curves"]
    rows = _episode_rows(c)
    algos = list(dict.fromkeys(v.setting("prefill", cid)["algo"] for cid in v.ids("prefill")))
    pairs = [
        (a, c[v.find("prefill", algo=a, prefill="random")], c[v.find("prefill", algo=a, prefill="hold")]) for a in algos
    ]
    verdicts = "; ".join(
        f"{ALGO_NAMES[a]}: random is {rules.compare(rnd['return_all'], hold['return_all'])} in mean return"
        for a, rnd, hold in pairs
    )
    return (
        "### Prefill: hold vs random\n\n"
        f"![prefill]({rel}/prefill.png)\n\n"
        "Before the first command arrives (k steps each episode) the world either holds (ours) or "
        "applies seeded random actions, which the learner does not see.\n\n"
        + _table(EPISODE_COLUMNS, rows)
        + f"\n\n{verdicts}.\n"
    )


def _switch(v: _View, rel: str) -> str:
    c = v.f["switch"]["curves"]
    cid0 = next(iter(c))
    m0 = c[cid0]
    at, old, new = m0["switch_at"], m0["delay_before"], m0["delay_after"]
    rows = [
        (
            m["label"],
            _m(m["steps_to_switch"]),
            f"{m['never_switched_runs']} of {m['steps_to_switch']['n'] + m['never_switched_runs']}",
            _m(m["share_new_k_after_switch"], 2),
            _m(m["reward_after_switch"], 2),
            _m(m["constant_reward"], 2),
            _m(m["constant_share_true_k"], 3),
        )
        for m in c.values()
    ]
    s0 = v.setting("switch", switch_id(cid0))
    return (
        f"### Delay change {old} → {new} at step {at}, confidence window W\n\n"
        f"![switch]({rel}/switch.png)\n\n"
        "This ablation runs only on the cliff edge, which is one endless episode: there the episode "
        "and run confidence scopes are the same thing (t and T are never reset), so its result holds "
        "for either confidence scope in that one case only; on the maze the episode scope would "
        "reset the counts every episode and the question would differ.\n\n"
        f"{ALGO_NAMES[s0['algo']]} (kmax {s0['kmax']}) on the cliff edge with `--delay {s0['delay']}`, and the "
        f"same learner with a constant delay {old} for the cost of forgetting. 'Steps to switch' counts the "
        f"steps after the change until the choice is {new} on every later step (runs that never get there "
        "are counted apart).\n\n"
        + _table(
            (
                "curve",
                "steps to switch",
                "runs never switched",
                f"share of k={new} after the change",
                "reward/step after the change",
                "constant delay: reward/step",
                "constant delay: true k share",
            ),
            rows,
        )
        + "\n\n"
        + _switch_text(v)
        + "\n"
    )


def _switch_text(v: _View) -> str:
    """What the switch table shows, per world, from its numbers."""
    c = v.f["switch"]["curves"]
    out = []
    for world in _worlds(v, "switch"):
        rows = {
            v.setting("switch", cid)["confidence_window"]: m
            for cid, m in c.items()
            if v.setting("switch", cid)["world"] == world
        }
        if 0 not in rows:
            continue
        base = rows[0]
        n = base["steps_to_switch"]["n"] + base["never_switched_runs"]
        wins = [w for w in sorted(rows) if w and rows[w]["never_switched_runs"] < base["never_switched_runs"]]
        cost = {w: rows[w]["constant_reward"]["mean"] - base["constant_reward"]["mean"] for w in sorted(rows) if w}
        out.append(
            f"{WORLD_SHORT[world]}: with every prediction counted (W = 0, the paper) {base['never_switched_runs']} "
            f"of {n} runs never switch to k = {base['delay_after']} for good; "
            + (
                f"a window switches in more runs for W = {', '.join(map(str, wins))}"
                if wins
                else "no window switches in more runs"
            )
            + "; with a constant delay the window changes the reward per step by "
            + ", ".join(f"{d:+.2f} (W = {w})" for w, d in cost.items())
            + "."
        )
    return " ".join(out)


def _ablations(v: _View, rel: str) -> str:
    parts = [
        draw(v, rel)
        for key, draw in (("scope", _scope), ("early", _early_predict), ("prefill", _prefill), ("switch", _switch))
        if v.has(key)
    ]
    return "\n".join(parts)


def _gap(m: float | None, low: float | None, high: float | None) -> str:
    """The share of the gap from `low` (dsarsa-x) to `high` (the constant-delay reference)
    that `m` closes."""
    if m is None or low is None or high is None:
        return "n/a"
    if high <= low:
        return "no gap: dSARSA(λ)X is at or above the reference"
    return f"{(m - low) / (high - low):.0%}".replace("-0%", "0%")


def _mean(st: dict | None) -> float | None:
    return None if not st else st.get("mean")


def _holds(delay: str) -> tuple[float, float]:
    """For two consecutive commands with independent delays from `delay` (and no older
    command blocking them): P(the first is held two steps or more), P(it is overtaken)."""
    dist = parse_delay(delay)
    assert isinstance(dist, DelayDistribution), "the random-delay figures have random delays"
    pairs = [(a, pa, b, pb) for a, pa in zip(dist.ks, dist.ps) for b, pb in zip(dist.ks, dist.ps)]
    return sum(pa * pb for a, pa, b, pb in pairs if b > a), sum(pa * pb for a, pa, b, pb in pairs if b < a)


def _delay_name(delay: str) -> str:
    """A random-delay figure's delay as its column says it: its name, then the delay."""
    return f"{next(name for name, d in RANDOM_DELAYS.items() if d == delay)} {delay}"


def _random_table(v: _View, figs: Sequence[str]) -> list[str]:
    """One world's table: each learner's metric under each delay, the told diagnostic and
    the share of the gap each closes."""
    metric = v.metric(figs[0])
    told = v.d.get("told", {})
    head = ["learner", *(_delay_name(v.setting(f, "x")["delay"]) for f in figs)]
    rows = [[v.label(figs[0], cid), *(_m(v.c(f, cid)[metric], 2) for f in figs)] for cid in v.ids(figs[0])]
    if all(f in told for f in figs):
        rows.append(["dSARSA(λ)R told each arrival (diagnostic)", *(_m(told[f][metric], 2) for f in figs)])
    for name, get in (
        ("with acks", lambda f: v.c(f, "r-ack")[metric]),
        ("without acks", lambda f: v.c(f, "r")[metric]),
        ("told (diagnostic)", lambda f: told.get(f, {}).get(metric)),
    ):
        rows.append(
            [
                f"gap closed by dSARSA(λ)R {name}",
                *(_gap(_mean(get(f)), _mean(v.c(f, "x")[metric]), _mean(v.c(f, "reference")[metric])) for f in figs),
            ]
        )
    what = "reward per step, whole run" if metric == "reward_all" else "mean return per episode"
    return [f"{what} (mean ± sd over runs):", "", _table(head, rows), ""]


def _random(v: _View, rel: str) -> str:
    keys = [k for k in v.f if k.startswith("random-") and k not in RANDOM_ABLATIONS]
    worlds = list(dict.fromkeys(v.setting(k, "x")["world"] for k in keys))
    delays = list(dict.fromkeys(v.setting(k, "x")["delay"] for k in keys))
    risk = "; ".join(
        f"{_delay_name(delay)}: held two steps or more {_holds(delay)[0]:.0%}, overtaken {_holds(delay)[1]:.0%}"
        for delay in delays
    )
    x0 = next(iter(keys), None)
    out = [
        "## Beyond the paper: random delays",
        "",
        "Each command's delay is drawn anew (`--delay 3-7`, or a distribution), and the link is ordered: "
        "command n arrives at step max(n + d_n, the arrival of command n-1), each step applies the newest "
        "arrived command and holds it while nothing newer comes, and a command overtaken on arrival is never "
        "applied. dSARSA(λ)R (slave/jitter.py) learns the applied actions' model, the delay distribution and "
        "Q from the acknowledged commands (`--ack`), and scores each action by the expected value of holding "
        "it from where the model expects it to take effect until the next command arrives. Without acks it "
        "infers the applied command from the transition. The reference is dSARSA(λ)k on the constant "
        "delay 5; the gap closed is (learner - dSARSA(λ)X) / (reference - dSARSA(λ)X). The diagnostic is "
        "dSARSA(λ)R with acks told, before it acts, when its command and the next will arrive.",
        "",
    ]
    if x0 is not None:
        out += [f"The learners' bound is kmax = {v.setting(x0, 'x')['kmax']}.", ""]
    for w in worlds:
        figs = [k for k in keys if v.setting(k, "x")["world"] == w]
        out += [f"### {WORLD_NAMES.get(w, w)}", "", *_random_table(v, figs)]
        out += [f"![{f}]({rel}/{v.f[f]['png']})\n" for f in figs] + [""]
    out += [
        "### Where the gap comes from",
        "",
        "A command is held until the next one arrives, and the next one's delay is drawn after this one "
        f"is sent. For two consecutive commands not blocked by older ones: {risk}. On the cliff, a RIGHT "
        "from the state below the top falls off whenever it is held two steps, so a learner that cannot "
        "know the next command's delay either takes that risk or waits below the top; the diagnostic, "
        "told both arrivals, never has to. Two hypotheses for what remains between the diagnostic and the "
        "reference, which the last two tables test: the exploration, since every learner keeps its policy "
        "and a random command held for several steps costs several steps; and the discount, since with "
        "the paper's γ a learner weighs a fall on a hold's second step at γ of its cost and the climb "
        "back at γ² and less, so a RIGHT below the top is worth nearly as much to it as waiting.",
        "",
    ]
    for g, change in RANDOM_ABLATIONS.items():
        if "policy" not in change or not v.has(g):
            continue
        metric = v.metric(g)
        rows = [[v.label(g, cid), _m(v.c(g, cid)[metric], 2)] for cid in v.ids(g)]
        rows.append(
            [
                "gap closed by dSARSA(λ)R with acks",
                _gap(_mean(v.c(g, "r-ack")[metric]), _mean(v.c(g, "x")[metric]), _mean(v.c(g, "reference")[metric])),
            ]
        )
        out += [
            f"### {v.f[g]['title'].split(': ', 1)[1]}",
            "",
            f"The same cliff comparison with every learner on {_policy(v.setting(g, 'x')['policy'])}: "
            "reward per step, whole run (mean ± sd over runs).",
            "",
            _table(["learner", "reward per step"], rows),
            "",
            f"![{g}]({rel}/{v.f[g]['png']})",
            "",
        ]
    out += _discount_sweep(v, rel)
    return "\n".join(out)


#: The discount sweep's columns: the curves it compares.
SWEPT = ("r-ack", "r", "x", "reference")


def _discount_sweep(v: _View, rel: str) -> list[str]:
    """The cliff comparison under the uniform delay at each discount of the sweep (its first
    row is the comparison itself), the gap each discount leaves, and each learner at the
    discount best for it."""
    base = random_key("cliff", "uniform")
    figs = [base, *(g for g, change in RANDOM_ABLATIONS.items() if "gamma" in change)]
    figs = [f for f in figs if all(c in v.ids(f) and _mean(v.c(f, c)["reward_all"]) is not None for c in SWEPT)]
    if base not in figs or len(figs) < 2:
        return []
    gamma = {f: v.setting(f, "x")["gamma"] for f in figs}
    mean: dict[tuple[str, str], float] = {(f, c): v.c(f, c)["reward_all"]["mean"] for f in figs for c in SWEPT}
    head = ["γ", *(v.label(base, c) for c in SWEPT), "gap closed by dSARSA(λ)R with acks"]
    rows = [
        [
            f"{gamma[f]:g}" + (" (the paper's)" if f == base else ""),
            *(_m(v.c(f, c)["reward_all"], 2) for c in SWEPT),
            _gap(mean[(f, "r-ack")], mean[(f, "x")], mean[(f, "reference")]),
        ]
        for f in figs
    ]
    best = {c: max(figs, key=lambda f: mean[(f, c)]) for c in SWEPT}
    rows.append(
        [
            "each learner's best",
            *(f"{mean[(best[c], c)]:.2f} (γ {gamma[best[c]]:g})" for c in SWEPT),
            _gap(mean[(best["r-ack"], "r-ack")], mean[(best["x"], "x")], mean[(best["reference"], "reference")]),
        ]
    )
    return [
        f"### delay uniform {RANDOM_DELAYS['uniform']} on the cliff edge: the discount sweep",
        "",
        "The cliff comparison with every learner on each discount (the paper's policy), reward per step, "
        "whole run (mean ± sd over runs). The last row takes each learner at the discount best for it, "
        "chosen on the same runs it reports: the maximum of noisy means is optimistic, the more so the "
        "wider a learner's spread over runs.",
        "",
        _table(head, rows),
        "",
        *(f"![{f}]({rel}/{v.f[f]['png']})\n" for f in figs if f != base),
    ]


def render(summary: dict, rel: str) -> str:
    """The whole report, from a `dsarsa figures` summary; `rel` is the figure folder
    relative to the report. Adds the claims to the summary."""
    v = _View(summary)
    rows = claims(summary)
    summary["claims"] = rows
    t = summary.get("timing", {})
    out = [
        "# Reproducing Saito, Narisawa & Shinohara (ICAART 2012), section 5",
        "",
        "Generated by `dsarsa figures` from its `summary.json`; every number below comes from it. "
        f"{summary['runs']} runs per curve, seeds {summary['seed']}..{summary['seed'] + summary['runs'] - 1} "
        "(run r of every curve uses seed + r). **A ± B is the mean ± sd over those runs** (the "
        "seed-to-seed spread); plots show the mean and the 25-75 percentile band.",
        "",
        f"Regenerate: `dsarsa figures --out docs/figures --report docs/REPRODUCTION.md --runs "
        f"{summary['runs']} --seed {summary['seed']}"
        + (" --only paper,random" if any(key.startswith("random-") for key in v.f) else "")
        + "`.",
        "",
        f"Elapsed: {summary['elapsed_seconds']:.1f} s in all ({t.get('pool_seconds', 0):.1f} s for "
        f"{t.get('tasks', 0)} runs, {t.get('total_steps', 0):,} steps, on {summary['jobs']} processes); "
        "the machine was shared, so timings are noisy.",
        "",
    ]
    if isinstance(summary.get("provenance"), dict):
        out += [f"Code: {describe(summary['provenance'])}.", ""]
    if "cells" in v.f.get("fig1", {}).get("world", {}):
        out += ["## Readings", "", _readings(v)]
    if rows:
        counts = {x: sum(r["verdict"] == x for r in rows) for x in rules.VERDICTS}
        out += [
            "## Claims of section 5, side by side",
            "",
            rules.RULES,
            "",
            ", ".join(f"{n} {x}" for x, n in counts.items()) + ".",
            "",
            "| # | figure | world | paper | ours | verdict | reason |",
            "|---|---|---|---|---|---|---|",
        ]
        for i, r in enumerate(rows, 1):
            out.append(
                f"| {i} | {r['figure']} | {r['world']} | {r['paper']} | {r['ours']} | "
                f"**{r['verdict']}** | {r['reason']} |"
            )
        out.append("")
    out += ["## Figures", ""]
    for key, f in v.f.items():
        if f["kind"] in ("drawing", "episodes", "steps", "delay") and key.startswith("fig"):
            out += [
                f"### {f['title']}",
                "",
                f"![{key}]({rel}/{f['png']})",
                "",
                f"Data: `{f['csv']}` beside the PNG (written by the command).",
                "",
            ]
    abl = _ablations(v, rel)
    if abl:
        out += ["## Ablations the paper did not run", "", abl]
    if any(key.startswith("random-") for key in v.f):
        out += [_random(v, rel), ""]
    if summary["settings"]:
        out += ["## Settings of every curve", "", _settings_table(summary), ""]
    return "\n".join(out) + "\n"
