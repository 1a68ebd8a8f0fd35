"""The reproduction report: the paper's section-5 claims beside our measured numbers.

Everything numeric here is read from the `dsarsa figures` summary; nothing is typed in
except the paper's own numbers (quoted, with their section) and the verdict rules below.

Verdict rules (higher is better for returns and rewards):
  * "A as good as B": mean(A) >= mean(B) - max(2 se, 10% |mean(B)|), se of the difference
    of the two means over runs.
  * a number the paper states: reproduced if it lies within 2 se of our mean and within
    25% of it; partly if only within 2 se; not otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

PAPER_FIRST_EPISODE = {15: 51.3, 10: 43.7, 5: 52.0}     # section 5.1.1
PAPER_SETTLE_STEPS = 60                                  # section 5.1.1: "before 60 steps"
QUICK_SHARE = 0.05                                       # "quickly": within 5% of the run


def _m(st: dict | None, nd: int = 1) -> str:
    if not st or st.get("mean") is None:
        return "n/a"
    return f"{st['mean']:.{nd}f} ± {st['sd']:.{nd}f}"


def _se(st: dict) -> float:
    return st["sd"] / math.sqrt(st["n"]) if st["n"] > 1 else 0.0


def as_good(a: dict, b: dict, rel: float = 0.10) -> bool:
    tol = max(2 * math.hypot(_se(a), _se(b)), rel * abs(b["mean"]))
    return a["mean"] >= b["mean"] - tol


def matches(value: float, st: dict) -> str:
    near = abs(st["mean"] - value) <= 2 * _se(st)
    close = abs(st["mean"] - value) <= 0.25 * abs(value)
    return "reproduced" if near and close else "partly" if near else "not"


class _View:
    """Read the summary by figure and curve label."""

    def __init__(self, summary: dict):
        self.s = summary
        self.f = summary["figures"]

    def has(self, *keys: str) -> bool:
        return all(k in self.f for k in keys)

    def c(self, fig: str, label: str) -> dict:
        return self.f[fig]["curves"][label]

    def metric(self, fig: str) -> str:
        return "return_all" if self.f[fig]["kind"] == "episodes" else "reward_all"


_WORLDS = (("fig2", "fig3", "fig4", "W-maze", 15), ("fig5", "fig6", "fig7", "noisy W-maze", 5),
           ("fig9", "fig10", "fig11", "cliff edge", 15), ("fig12", "fig13", "fig14", "noisy cliff edge", 15))


def _labels(fig: str, v: _View) -> dict:
    labels = list(v.f[fig]["curves"])
    pick = lambda start: next(lb for lb in labels if lb.startswith(start))  # noqa: E731
    dsarsa = [lb for lb in labels if lb.startswith("dSARSA(λ) (")]
    return {"ideal": pick("Sarsa(λ) with no delay"), "sarsa": "Sarsa(λ)", "dsarsa": dsarsa,
            "mbs": "MBS+R-max", "k": pick("dSARSA(λ)k"), "x": pick("dSARSA(λ)X")}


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
        ideal, k = v.c(cmp_, L["ideal"])[met], kc[met]
        ref = dict(ideal)
        if maze:                       # the hold prefill: k steps of every episode are lost
            ref["mean"] = ideal["mean"] - 5
        base = {lb: v.c(cmp_, lb)[met] for lb in [L["sarsa"], *L["dsarsa"]]}
        a_ok = as_good(k, ref)
        b_ok = all(not as_good(b, ref) for b in base.values())
        order = all(k["mean"] > b["mean"] for b in base.values())
        verdict = "reproduced" if a_ok and b_ok else "partly" if (b_ok and order) or a_ok else "not"
        ours = (f"{what}: Sarsa(λ) no delay {_m(ideal)}"
                + (f" (minus the 5 held steps: {ref['mean']:.1f})" if maze else "")
                + f"; dSARSA(λ)k {_m(k)}; Sarsa(λ) {_m(base['Sarsa(λ)'])}; "
                + "; ".join(f"{lb} {_m(base[lb])}" for lb in L["dsarsa"]))
        tol = max(2 * math.hypot(_se(k), _se(ref)), 0.10 * abs(ref["mean"]))
        early = "dSARSA(λ)k, early predict" if cmp_ == "fig2" else "noisy W-maze, dSARSA(λ)k, early predict"
        e = v.c("early", early) if v.has("early") and early in v.f["early"]["curves"] else None
        helps = e is not None and not as_good(k, e["return_all"])
        if maze and not a_ok and helps:
            reason = (f"The ordering holds (dSARSA(λ)k far above Sarsa(λ) and dSARSA(λ)), but dSARSA(λ)k "
                      f"stays {ref['mean'] - k['mean']:.1f} below the reference (rule's tolerance {tol:.1f}). "
                      f"Algorithm 1 line 25 acts on Q(s_n) for n < k+2: with the hold prefill the agent sits "
                      f"at s_0 and sends k+2 greedy commands chosen for s_0 each episode, which overshoot. "
                      f"With --early-predict (ablation) dSARSA(λ)k gets {_m(e['return_all'])} over all "
                      f"episodes and {_m(e['return_last10'])} over the last 10"
                      + (f", against the hold optimum of -{hold_opt + 5:.2f} (5 held steps + mean "
                         f"shortest path {hold_opt:.2f})." if hold_opt is not None and cmp_ == "fig2"
                         else "."))
        elif verdict == "reproduced":
            reason = "dSARSA(λ)k recovers the reward the delay costs Sarsa(λ); the baselines do not."
        elif order and maze and e is not None:
            reason = (f"The ordering holds, but dSARSA(λ)k is {ref['mean'] - k['mean']:.1f} below the "
                      f"reference (rule's tolerance {tol:.1f}). The warm-up is not what costs here: with "
                      f"--early-predict it gets {_m(e['return_all'])}. With noise each of the k pending "
                      f"actions may slip, so the predicted state ŝ_(n+k) is often wrong.")
        elif order:
            reason = (f"The ordering holds, but dSARSA(λ)k is {ref['mean'] - k['mean']:.2f} below the "
                      f"reference, more than the rule's tolerance {tol:.2f}: with noise, each of the k "
                      f"pending actions may slip, so the predicted state ŝ_(n+k) is often wrong.")
        else:
            reason = "The ordering does not hold: see the numbers."
        out.append(dict(id=f"{cmp_}-ideal", figure=cmp_, world=name,
                        paper="dSARSA(λ)k with the true k is as good as Sarsa(λ) with no delay, "
                              "while dSARSA(λ) and Sarsa(λ) are not (5.1.1; 5.2: same tendency).",
                        ours=ours, verdict=verdict, reason=reason))

        if v.has(wrong):
            W = {kk: v.c(wrong, f"dSARSA(λ)k (k={kk})") for kk in (4, 5, 6)}
            worse = {kk: not as_good(W[kk][met], W[5][met]) for kk in (4, 6)}
            verdict = "reproduced" if all(worse.values()) else "partly" if any(worse.values()) else "not"
            ours = "; ".join(f"k={kk} {_m(W[kk][met])}" for kk in (4, 5, 6)) + f" ({what})"
            if maze:
                ours += "; episodes cut at the cap: " + ", ".join(
                    f"k={kk} {W[kk]['truncated_episodes']}" for kk in (4, 5, 6))
            reason = ("Both wrong delays lose clearly." if verdict == "reproduced" else
                      "One wrong delay is close to the true one in our world (not investigated "
                      "further; our W-maze is small, so a prediction one step too far often still "
                      "ends against the same wall).")
            out.append(dict(id=f"{wrong}-wrongk", figure=wrong, world=name,
                            paper="dSARSA(λ)k with a wrong k (4, 6) converges very slowly compared "
                                  "to the true k = 5 (5.1.1).",
                            ours=ours, verdict=verdict, reason=reason))

        x = v.c(cmp_, L["x"])
        ok = as_good(x[met], k)
        extra = ""
        if maze:
            ok10 = as_good(x["return_last10"], kc["return_last10"])
            extra = f"; last 10 episodes: dSARSA(λ)X {_m(x['return_last10'])}, dSARSA(λ)k {_m(kc['return_last10'])}"
            verdict = "reproduced" if ok and ok10 else "partly" if ok or ok10 else "not"
        else:
            verdict = "reproduced" if ok else "not"
        out.append(dict(id=f"{cmp_}-x", figure=cmp_, world=name,
                        paper=f"dSARSA(λ)X (kmax={kmax}) learns as quickly as dSARSA(λ)k with the true k.",
                        ours=f"{what}: dSARSA(λ)X {_m(x[met])}, dSARSA(λ)k {_m(k)}{extra}; "
                             f"true k chosen on {_m(x['true_k_share'], 2)} of the steps (warm-up left out)",
                        verdict=verdict,
                        reason=f"The master chooses slave 5 on {x['true_k_share']['mean']:.0%} of the steps "
                               "after warm-up, and its other choices cost little here."
                        if verdict == "reproduced" else
                        "Early in each episode the master often picks other slaves (the confidence is reset "
                        "per episode, and slaves that tie with slave 5 are picked at random), which costs "
                        "steps; see the scope ablation."))

        mbs = v.c(cmp_, L["mbs"])
        ge, le = as_good(mbs[met], k), as_good(k, mbs[met])
        verdict = "reproduced" if ge and le else "partly" if ge else "not"
        out.append(dict(id=f"{cmp_}-mbs", figure=cmp_, world=name,
                        paper="MBS+R-max is as good as dSARSA(λ)k (5.1.1, 6: \"dSARSA(λ)k performs as "
                              "accurate as MBS+R-max\"); not run on the cliff by the paper.",
                        ours=f"{what}: MBS+R-max {_m(mbs[met])}, dSARSA(λ)k {_m(k)}",
                        verdict=verdict,
                        reason="Equal within the rule." if verdict == "reproduced" else
                        ("MBS+R-max is clearly better. " + (
                            "It has the exact model after K1 = 1 visit per pair (deterministic world) and "
                            "plans greedily" if "noisy" not in name else
                            "Its K1 = 10-sample model is good enough to plan greedily through the noise")
                         + (", while dSARSA(λ)k loses the k+2 warm-up steps of each episode (see the "
                            "early-predict ablation)." if maze else
                            ", while dSARSA(λ)k keeps exploring with softmax (Sarsa(λ) with no delay "
                            "does no better)."))
                        if ge else "MBS+R-max is worse here."))

        if v.has(delay):
            D = v.f[delay]
            curves = {m_: D["curves"][f"dSARSA(λ)X (kmax={m_})"] for m_ in (5, 10, 15)}
            settle = D.get("mean_curve_settle", {})
            if maze and cmp_ == "fig2":
                rows = []
                for m_ in (15, 10, 5):
                    st = curves[m_]["first_episode_steps"]
                    rows.append((m_, st, matches(PAPER_FIRST_EPISODE[m_], st)))
                verdicts = [r[2] for r in rows]
                verdict = ("reproduced" if all(x_ == "reproduced" for x_ in verdicts) else
                           "not" if all(x_ == "not" for x_ in verdicts) else "partly")
                out.append(dict(id="fig4-first", figure=delay, world=name,
                                paper="dSARSA(λ)X's first episode takes 51.3 / 43.7 / 52.0 steps for "
                                      "kmax 15 / 10 / 5 (5.1.1).",
                                ours="; ".join(f"kmax {m_}: {_m(st)} ({vv})" for m_, st, vv in rows),
                                verdict=verdict,
                                reason="The first episode is an untrained greedy walk from a random start: "
                                       "its spread over runs is as large as its mean, so only the order "
                                       "of magnitude can be compared; our W-maze is a reconstruction."))
                ok60 = [settle.get(f"dSARSA(λ)X (kmax={m_})") for m_ in (5, 10, 15)]
                good = [s_ is not None and s_ <= PAPER_SETTLE_STEPS for s_ in ok60]
                ep1 = [curves[m_]["settled_within_episode1_runs"] for m_ in (5, 10, 15)]
                verdict = "reproduced" if all(good) else "partly" if any(good) or min(ep1) > 0 else "not"
                out.append(dict(id="fig4-settle", figure=delay, world=name,
                                paper="The predicted delay converges to 5 before 60 steps for kmax 5, 10, 15, "
                                      "so the estimate is done before the first episode ends (5.1.1).",
                                ours="mean curve within 0.5 of 5 from step (kmax 5 / 10 / 15): "
                                     + " / ".join("never" if s_ is None else str(s_) for s_ in ok60)
                                     + f" (plot horizon {D['horizon']}); runs whose choice is 5 on every "
                                       "step after warm-up to the end of episode 1: "
                                     + " / ".join(f"{n_} of {curves[m_]['runs']}"
                                                  for n_, m_ in zip(ep1, (5, 10, 15)))
                                     + "; true k share after warm-up: "
                                     + " / ".join(_m(curves[m_]["true_k_share"], 2) for m_ in (5, 10, 15)),
                                verdict=verdict,
                                reason="Under the paper's episode scope every episode restarts the estimate. "
                                       "The wrong choices after warm-up are mostly ties: another slave has the "
                                       "same confidence as slave 5 (in a deterministic maze several slaves "
                                       "predict perfectly for a while, and slaves k > 5 start each episode "
                                       "with only a few predictions), and the master's random tie-break picks "
                                       "it; more slaves, more ties. The run scope (ablation) removes most "
                                       "of this."))
            elif maze:
                three = [curves[m_]["settled_in_first_three_episodes"] for m_ in (5, 10, 15)]
                runs = curves[5]["runs"]
                verdict = ("reproduced" if min(three) >= 0.8 * runs else
                           "partly" if max(three) > 0 else "not")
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
                                     + scope,
                                verdict=verdict,
                                reason="The estimate is restarted every episode (episode scope), and noise "
                                       "makes slave 5 miss too, so another slave sometimes wins a step; "
                                       "most steps still use k = 5."))
            else:
                steps = v.f[cmp_]["curves"][L["k"]]["total_steps"] / max(v.f[cmp_]["curves"][L["k"]]["runs"], 1)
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
                                reason=f"One endless episode, so the confidence is never reset; rule: settled "
                                       f"for good within {QUICK_SHARE:.0%} of the run in every run."))
    if v.has("fig5"):
        L, met = _labels("fig5", v), "return_all"
        k = v.c("fig5", L["k"])[met]
        others = {lb: v.c("fig5", lb)[met] for lb in [L["sarsa"], *L["dsarsa"], L["mbs"]]}
        beats = {lb: k["mean"] > st["mean"] for lb, st in others.items()}
        verdict = "reproduced" if all(beats.values()) else "partly" if any(beats.values()) else "not"
        n_ep = next(st for st in v.s["settings"] if st["figure"] == "fig5")["episodes"]
        out.append(dict(id="fig5-known", figure="fig5", world="noisy W-maze",
                        paper="With known delay, dSARSA(λ)k is more efficient than the other algorithms; "
                              "all stay below Sarsa(λ) with no delay (5.1.2).",
                        ours=f"mean return over the {n_ep} episodes: dSARSA(λ)k {_m(k)}; "
                             + "; ".join(f"{lb} {_m(st)}" for lb, st in others.items())
                             + f"; no delay {_m(v.c('fig5', L['ideal'])[met])}",
                        verdict=verdict,
                        reason="dSARSA(λ)k beats Sarsa(λ) and dSARSA(λ) but not MBS+R-max."
                        if verdict == "partly" else "As the paper says."))
    t = summary.get("timing", {}).get("cliff_one_run_seconds")
    if t:
        out.append(dict(id="fig9-mbs-time", figure="fig9", world="cliff edge",
                        paper="MBS+R-max \"was very slow so that it could not be executed for cliff edge "
                              "problem\" (5).",
                        ours="one run of " + f"{summary['timing']['cliff_steps_per_run']} steps, alone in one "
                             "process: " + "; ".join(f"{lb} {s_:.2f} s" for lb, s_ in t.items()),
                        verdict="not",
                        reason=f"Our MBS+R-max plans over the {v.f.get('fig8', {}).get('world', {}).get('h', 'h')} undelayed states only (the delayed actions are "
                               "simulated, not added to the state) and replans only when a pair becomes known, "
                               "so it is cheap; the paper's implementation is not described."))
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
  maze this makes k = 5 steps of every delayed episode unavoidable, so we compare with the
  no-delay reference minus 5.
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
  steps; "warm-up" means the first k+2 = 7 steps of each episode, where slave 5 has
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
            f"dSARSA(λ)X (kmax 15) on the cliff edge with `--delay 5@0,2@{at}`, and the same learner with a "
            "constant delay 5 for the cost of forgetting. 'Steps to switch' counts the steps after the change "
            "until the choice is 2 on every later step (runs that never get there are counted apart).\n\n"
            + _table(("curve", "steps to switch", "runs never switched", "share of k=2 after the change",
                      "reward/step after the change", "constant delay: reward/step",
                      "constant delay: true k share"), rows)
            + "\n\nWith every prediction counted (W = 0, the paper) the old slave's long record keeps it "
              "ahead after the change; a window of W predictions forgets it. The cost with a constant "
              "delay is the difference between the last two columns across W.\n")
    return "\n".join(parts)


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
                                                    cliff_steps=cliff_steps, horizons=horizons)]
    if rows:
        counts = {x: sum(r["verdict"] == x for r in rows) for x in ("reproduced", "partly", "not")}
        out += ["## Claims of section 5, side by side", "",
                f"{counts['reproduced']} reproduced, {counts['partly']} partly, {counts['not']} not.", "",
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
