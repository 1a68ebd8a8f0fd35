"""dSARSA(λ)R: one slave for a random, ordered control delay of at most kmax (beyond the paper).

The delay line of envsvc/delayline.py draws each command's delay at random; the link is
ordered, each step applies the newest arrived command and holds it until a newer one
arrives, and a command overtaken on arrival is never applied. Picking one k, as
dSARSA(λ)X does, then mispredicts whenever the delay moves. This slave learns what the
link does instead, from what crosses it:

* the applied command: with acknowledgements (`--ack`) each Observation says which
  command step produced it; without them the slave infers it, as the command that best
  explains the observed transition under its model and its delay estimate (the MAP of the
  two, a hard-EM choice of ours);
* the model: Memorize and Predict of Algorithm 1 (line 21, line 22's ML successor) on
  (s_{j}, b_{j}, s_{j+1}) with b_j the action really applied at step j, and the mean
  reward of each pair;
* Q: Sarsa(λ) (Algorithm 1's lines 10-20 with k = 0) on the applied actions at the true
  states. A random delay makes the world a Markov decision process on the state and the
  pending commands (Katsikopoulos & Engelbrecht, "Markov decision processes with delays
  and asynchronous cost collection", IEEE TAC 48(4), 2003); as Algorithm 1 does, this
  slave keeps Q on the state alone and carries the pending commands in its prediction;
* the delay distribution: slave/arrivals.py's estimate from the acknowledged arrivals.

To act at step t (Algorithm 1's lines 22-25, generalised), it computes exactly, by the
arrival chain of slave/arrivals.py, the distribution of (A_t, ŝ_{A_t}): when its command
will take effect and the state the ML model reaches by then through the commands expected
to be applied until then (Predict of line 22, rolled through a random schedule). Then, as
the planning of model-based simulation does (Walsh, Nouri, Li & Littman, "Learning and
planning in environments with delayed feedback", Autonomous Agents and Multi-Agent
Systems 18, 2009), it scores each action by
what holding it does: the expected value of applying a for the h steps until the next
command arrives, h drawn from the learned delay,

    V(a) = Σ P(A_t, ŝ) Σ_h P(h | A_t) [ Σ_{q<h-1} γ^q R̂(y_q, a) + γ^{h-1} Q(y_{h-1}, a) ],

with y_0 = ŝ and y_{q+1} the ML successor of (y_q, a), and selects from V with the run's
policy π (line 25's π on V instead of Q(ŝ, ·)). Choices the paper cannot make for us:
outcomes where the command is overtaken change no action's value and are left out; where
every outcome overtakes it, π acts on Q(s_t, ·); a pair never seen has R̂ unknown, so the
hold's sum bootstraps on Q at the first such pair; the prefill (no command yet) is taken to
leave the state as it is.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from dsarsa.common.errors import require
from dsarsa.common.messages import NO_ACK, Feedback, Proposal
from dsarsa.slave.arrivals import AckTracker, DelayEstimate, arrival_outcomes
from dsarsa.slave.bank import LearnerOptions, check_next
from dsarsa.slave.policies import UniformStream

#: The smoothing of the model's likelihood when the applied command is inferred: an
#: outcome seen c times out of n has likelihood (c + SMOOTH) / (n + SMOOTH · S).
SMOOTH = 0.1
#: Without acks, the share of the uniform distribution kept in the delay estimate, so
#: that the arrivals it infers can move away from a wrong early estimate.
FLOOR = 0.05
#: Without acks: the posterior share the inferred action needs before the model learns
#: from the step.
SURE = 0.95


class Recent:
    """A list indexed by step that keeps only its last `keep` items (at least): what the
    learner reads of an episode's history lies within kmax + 3 steps of the newest, so an
    endless episode costs bounded memory. Reading a trimmed step raises IndexError."""

    __slots__ = ("keep", "base", "items")

    def __init__(self, keep: int, first: list | None = None):
        self.keep, self.base = keep, 0
        self.items: list = list(first or [])

    def append(self, x) -> None:
        items = self.items
        items.append(x)
        if len(items) >= 2 * self.keep:
            cut = len(items) - self.keep
            del items[:cut]
            self.base += cut

    def __getitem__(self, i: int):
        if i < self.base:
            raise IndexError(f"step {i} is no longer kept (kept from {self.base})")
        return self.items[i - self.base]

    def __len__(self) -> int:
        return self.base + len(self.items)


class DSarsaR:
    """The slave of dSARSA(λ)R (the module's docstring), named by its bound kmax."""

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        kmax: int,
        options: LearnerOptions,
        rng: np.random.Generator,
        acks: bool,
        told: Callable[[int], dict[int, int]] | None = None,
    ):
        """`told`, a diagnostic, tells the learner in advance the arrival step of every
        command in flight and of the commands of steps t and t+1 (the delay line's
        arrivals_ahead(t)); it then acts on the one outcome instead of the distribution."""
        require(kmax >= 0, f"--kmax must be >= 0, got {kmax}")
        self.told = told
        self.ks = [kmax]
        self.kmax, self.opt, self.acks = kmax, options, acks
        self.n_states, self.n_actions = S, A = n_states, n_actions
        self.Q = [0.0] * (S * A)
        self.ml = [s for s in range(S) for _ in range(A)]  # unseen pairs predict s itself
        self.counts: dict[int, dict[int, int]] = {}  # pair -> successor -> count
        self.visits = [0] * (S * A)
        self.rsum = [0.0] * (S * A)
        self.delays = DelayEstimate(kmax, 0.0 if acks else FLOOR)
        self._window_counts: dict[int, dict[int, float]] = {}  # without acks: the window model
        self._window_visits: dict[int, float] = {}
        self.tracker = AckTracker(self.delays)
        self._u = UniformStream([rng])
        self.hits = 0
        self.tries = 0
        self.episode = -1
        self._n = -1
        self._sure = True  # the inferred command is sure enough to learn the model from
        self._reset()

    def _reset(self) -> None:
        keep = self.kmax + 4
        self._states = Recent(keep)  # s_0 .. s_n
        self._actions = Recent(keep)  # a_0 .. a_{n-1}, as the master executed them
        self._applied = Recent(keep)  # b_0 .. b_{n-1}: the action applied (None: prefill, unknown)
        self._rewards = Recent(keep, [0.0])  # r_0 .. r_n
        self._traces: dict[int, float] = {}
        self.tracker.reset()

    # -- Feedback in, Proposal out ------------------------------------------------------
    def observe(self, fb: Feedback) -> list[Proposal]:
        """Step n's Feedback in (learn), the slave's proposal out (none at an episode's
        end). A Feedback out of order, out of range or with an ack no honest link could
        send raises ValueError before anything is learned."""
        n = fb.step
        if n > 0:
            check_next(fb, self.episode, self._n)
            if not 0 <= fb.action < self.n_actions:
                raise ValueError(f"feedback action must be in [0, {self.n_actions}), got {fb.action!r}")
            if self.acks:
                self._check_ack(n, fb.ack)
        if not 0 <= fb.state < self.n_states:
            raise ValueError(f"feedback state must be in [0, {self.n_states}), got {fb.state!r}")
        if n == 0:
            self.episode = fb.episode
            self._reset()
        self._n = n
        self._states.append(fb.state)
        if n > 0:
            self._actions.append(fb.action)
            self._rewards.append(float(fb.reward))
            self._learn(n, self._applied_command(n, fb.ack))
        if fb.done or fb.truncated:
            if fb.done and self.opt.terminal_update:
                self._terminal(n)
            return []
        return [Proposal(fb.episode, n, self.kmax, self._choose(n), self.confidence)]

    @property
    def confidence(self) -> float:
        """The model's one-step hit rate on the applied actions (t/T of Algorithm 2)."""
        return self.hits / self.tries if self.tries else 0.0

    # -- the applied command -----------------------------------------------------------
    def _check_ack(self, n: int, ack: int) -> None:
        """The command applied at step n-1 is the newest applied so far or a newer one sent
        before step n (NO_ACK: the prefill, which a delay schedule that grows may give
        between commands)."""
        newest = self.tracker.newest
        if ack != NO_ACK and not max(newest, 0) <= ack < n:
            raise ValueError(f"ack {ack} at step {n}: the applied command is one of steps {max(newest, 0)}..{n - 1}")

    def _applied_command(self, n: int, ack: int) -> int:
        """c_{n-1}, the command applied at step n-1 (-1: the prefill, or no command: a delay
        schedule that grows leaves steps to the prefill, which tell nothing of the delay)."""
        if not self.acks:
            c = self._infer(n, self.tracker.newest)
        elif ack == NO_ACK:
            return -1
        else:
            c = ack
        self.tracker.step(n - 1, c)
        return c

    def _infer(self, n: int, newest: int) -> int:
        """c_{n-1} without acks: the MAP, under the delay estimate and the window model, of
        the commands that could have been applied at step n-1 (no older than the newest
        inferred, nor than n-1-kmax, which must have arrived). The window model counts
        s_{n-1} -> s_n once for every candidate's action, each with weight 1 / the number
        of candidates: it assumes no delay, and the applied action's effect stands out of
        it. The model proper learns from the step only when the MAP's action holds at
        least SURE of the posterior."""
        s0, s1, S, A = self._states[n - 1], self._states[n], self.n_states, self.n_actions
        lo = max(newest, n - 1 - self.kmax)
        window = [c for c in range(lo, n) if c >= 0]
        share = 1.0 / len(window) if window else 0.0
        wc, wv = self._window_counts, self._window_visits
        post: dict[int, float] = {}
        by_action: dict[int, float] = {}
        best, best_w, total = newest, -1.0, 0.0
        for c, prior in self.delays.tables().step(n - 1, newest, n - 1)[0]:
            if prior <= 0.0 or c < lo:
                continue
            a = self._actions[c] if c >= 0 else -1
            if c < 0:
                lik = 1.0 / S  # the prefill: no evidence either way
            else:
                pair = s0 * A + a
                lik = (wc.get(pair, {}).get(s1, 0.0) + SMOOTH) / (wv.get(pair, 0.0) + SMOOTH * S)
            w = post[c] = prior * lik
            by_action[a] = by_action.get(a, 0.0) + w
            total += w
            if w > best_w:
                best, best_w = c, w
        for c in window:
            pair = s0 * A + self._actions[c]
            row = wc.setdefault(pair, {})
            row[s1] = row.get(s1, 0.0) + share
            wv[pair] = wv.get(pair, 0.0) + share
        a = self._actions[best] if best >= 0 else -1
        self._sure = best >= 0 and total > 0.0 and by_action[a] >= SURE * total
        return best

    # -- learning ------------------------------------------------------------------------
    def _learn(self, n: int, c: int) -> None:
        """Step n's transition (s_{n-1}, b_{n-1}, r_n, s_n): the model, then Sarsa(λ) on the
        applied pair of step n-2 (Algorithm 1's lines 11-20 with k = 0)."""
        A = self.n_actions
        b = self._actions[c] if c >= 0 else None
        self._applied.append(b)
        s0, s1, r = self._states[n - 1], self._states[n], self._rewards[n]
        if b is not None and (self.acks or self._sure):
            self._memorize(s0 * A + b, s1, r)
        b0 = self._applied[n - 2] if n >= 2 else None
        if b is None or b0 is None:
            self._traces.clear()  # the applied action is unknown: no update, and no trace crosses it
            return
        opt = self.opt
        prev = self._states[n - 2] * A + b0
        delta = self._rewards[n - 1] + opt.gamma * self.Q[s0 * A + b] - self.Q[prev]
        self._update(prev, delta)

    def _terminal(self, n: int) -> None:
        """The final transition into a terminal s_n: δ = r_n - Q(s_{n-1}, b_{n-1})."""
        b = self._applied[n - 1]
        if b is None:
            return
        last = self._states[n - 1] * self.n_actions + b
        self._update(last, self._rewards[n] - self.Q[last])

    def _update(self, pair: int, delta: float) -> None:
        """Lines 12-20: decay every trace by γλ, clear the pair's state's other actions,
        set the pair's trace to 1, and add αδe to Q."""
        opt, A, Q, e = self.opt, self.n_actions, self.Q, self._traces
        gl = opt.gamma * opt.lam
        for key in e:
            e[key] *= gl
        row = pair - pair % A
        for a in range(row, row + A):
            e.pop(a, None)
        e[pair] = 1.0
        ad = opt.alpha * delta
        for key, v in e.items():
            Q[key] += ad * v

    def _memorize(self, pair: int, s1: int, r: float) -> None:
        """Line 21 on the applied pair, keeping ml the arg-max (ties to the lowest state),
        and the pair's reward; the hit rate counts the ML prediction made before."""
        guess = self.ml[pair]
        self.hits += guess == s1
        self.tries += 1
        seen = self.counts.setdefault(pair, {})
        c_new = seen[s1] = seen.get(s1, 0) + 1
        c_old = seen.get(guess, 0)
        if c_new > c_old or (c_new == c_old and s1 < guess):
            self.ml[pair] = s1
        self.visits[pair] += 1
        self.rsum[pair] += r

    # -- acting --------------------------------------------------------------------------
    def _roll(self, x: int, a: int | None) -> int:
        return x if a is None else self.ml[x * self.n_actions + a]

    def values(self, t: int) -> list[float]:
        """V(a) of the module's docstring for the command sent at step t."""
        A, S_t = self.n_actions, self._states[t]
        if self.told is not None:
            return self._told_values(t)
        tables = self.delays.tables()
        # Every command older than t-1-kmax has arrived by step t-1 on a link whose delays
        # are at most kmax, so the chain starts no further back (its odds are the same).
        newest = max(self.tracker.newest, t - 1 - self.kmax)
        outcomes, _ = arrival_outcomes(tables, t, newest, S_t, self._actions.__getitem__, self._roll)
        total = sum(w for w, _, _ in outcomes)
        if total <= 0.0:
            return self.Q[S_t * A : S_t * A + A]
        V = [0.0] * A
        holds_at = tables.holds
        top = max(holds_at[j - t][-1][0] for _, j, _ in outcomes)  # the longest hold any outcome has
        chains: dict[int, list[list[float]]] = {}  # x -> each action's hold values
        hold = self._hold_values
        for w, j, x in outcomes:
            holds = holds_at[j - t]
            of_x = chains.get(x)
            if of_x is None:
                of_x = chains[x] = [hold(x, a, top) for a in range(A)]
            for a in range(A):
                chain = of_x[a]
                v = 0.0
                for h, ph in holds:
                    v += ph * chain[h]
                V[a] += w * v
        return [v / total for v in V]

    def _told_values(self, t: int) -> list[float]:
        """V(a) for the one outcome the diagnostic is told: the state at A_t and the hold."""
        assert self.told is not None, "values() calls this only when told"
        arrival = self.told(t)
        A, x, c = self.n_actions, self._states[t], self.tracker.newest
        at, hold = arrival[t], arrival[t + 1] - arrival[t]
        if hold <= 0:  # overtaken: no action changes anything
            return self.Q[x * A : x * A + A]
        for j in range(t, at):  # the commands applied until A_t: the newest arrived at each step
            while c + 1 < t and arrival[c + 1] <= j:
                c += 1
            x = self._roll(x, self._actions[c] if c >= 0 else None)
        return [self._hold_values(x, a, hold)[hold] for a in range(A)]

    def _hold_values(self, x: int, a: int, top: int) -> list[float]:
        """[_, value of holding a for h = 1..top steps from x]: Σ_{q<h-1} γ^q R̂(y_q, a) +
        γ^{h-1} Q(y_{h-1}, a), bootstrapping on Q at the first pair never seen."""
        A, gamma, Q = self.n_actions, self.opt.gamma, self.Q
        out = [0.0]
        acc, disc, y, known = 0.0, 1.0, x, True
        for _ in range(top):
            pair = y * A + a
            out.append(acc + disc * Q[pair])
            if known and self.visits[pair]:
                acc += disc * self.rsum[pair] / self.visits[pair]
                disc *= gamma
                y = self.ml[pair]
            else:
                known = False  # R̂ unknown from here on: every longer hold bootstraps here
        return out

    def _choose(self, t: int) -> int:
        """Line 25's π on V."""
        v = np.array([self.values(t)])
        return int(self.opt.policy.select(v, self._u.next()[:1])[0])
