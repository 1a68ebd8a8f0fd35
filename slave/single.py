"""One dSARSA(λ)k slave on Python scalars: what each slave process of the service runs.

It is DSarsaBank's arithmetic for a bank of one, operation for operation and in the same
order, so the two give bitwise-equal proposals and tables (tests/test_properties.py holds
them so, and tests/test_algorithm1.py checks both by hand). A bank of one pays about 25
numpy calls on arrays of a few dozen numbers a step; here the tables are Python lists and
the eligibility traces a dict of their non-zero entries, which is several times cheaper,
above all with 16 processes taking turns on 2 cores and each starting from a cold cache.

Skipping the zero traces is exact: Q + αδ·0 is Q (Q is never -0.0 and αδ is finite). A
trace that decays to exactly 0.0 (at once when γλ = 0, else by underflow some 745/ln(1/γλ)
steps after it was set: 933 steps at γλ = 0.45) is dropped too, every TRIM_EVERY steps, so
the live traces are those set within that window and the last TRIM_EVERY steps, not every
pair the episode met (γλ = 1 never drops one).

The model is sparse: Memorize keeps, per (s, a), only the successors seen, with their
counts (one dict over the flat (s, a, s') index), so its size grows with what was seen,
not with S². ml, the arg-max successor of each pair, is kept incrementally as before, so
Predict (k look-ups in ml) and Memorize (two dict look-ups) cost O(1) per pending action,
whatever S is. A step costs O(k + live traces), with no O(S) term.

Memory is bounded: Algorithm 1 at step n reads only s_{n-2..n}, r_{n-1..n} and
a_{n-k-2..n-1}, so the history lists end at step n (index -1 is s_n, r_n and a_{n-1}) and
are cut back to those tails every TRIM_EVERY steps; one endless episode (the cliff) stays
small.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from dsarsa.common.errors import require
from dsarsa.common.messages import Feedback, Proposal
from dsarsa.slave.bank import Algorithm1Step, LearnerOptions, check_next
from dsarsa.slave.policies import UniformStream


class Slave(Algorithm1Step):
    """A dSARSA(λ)k slave with delay `k` (Algorithm 1 with section 4's slave changes)."""

    #: how often the history lists are cut back to what Algorithm 1 still reads.
    TRIM_EVERY = 64

    def __init__(self, n_states: int, n_actions: int, k: int, options: LearnerOptions, rng: np.random.Generator):
        require(k >= 0, f"slave delays must be >= 0, got {k}")
        S, A = n_states, n_actions
        self.n_states, self.n_actions, self.k, self.ks, self.opt = S, A, k, [k], options
        self._Q = [0.0] * (S * A)  # lines 1-3, flat (s, a)
        self._e: dict[int, float] = {}  # the non-zero traces
        # Memorize's tallies of the successors seen, at the flat (s, a, s') index; an
        # absent key is a zero count (sparse: no S x A x S table, see the module docstring).
        self._counts: dict[int, int] = {}
        # Unseen pairs predict s itself; ties in P̂ go to the lowest index (as in DSarsaBank).
        self._ml = [s for s in range(S) for _ in range(A)]
        self._t = self._T = 0
        self._window: deque[bool] | None = (
            deque(maxlen=options.confidence_window) if options.confidence_window else None
        )
        self._conf = 0.0
        self._uniforms = UniformStream([rng])
        self._gl = options.gamma * options.lam
        # The tails of the episode's history, each ending at the last step n observed.
        self._states: list[int] = []  # ..., s_{n-1}, s_n
        self._actions: list[int] = []  # ..., a_{n-2}, a_{n-1}
        self._rewards: list[float] = []  # ..., r_{n-1}, r_n
        self._keep = k + 2  # a_{n-k-2}, ..., a_{n-1}
        self._n = -1  # the last step observed
        self._trim_at = self.TRIM_EVERY
        self.episode = -1
        if options.warmup_bootstrap == "greedy":  # chosen once: the paper's rule pays nothing
            self._learn = self._learn_greedy_warmup  # type: ignore[method-assign]  # bound once per instance

    # -- the tables, as DSarsaBank holds them (one row per slave) ----------------------
    @property
    def Q(self) -> np.ndarray:
        return np.array(self._Q).reshape(1, self.n_states, self.n_actions)

    @property
    def e(self) -> np.ndarray:
        flat = np.zeros(self.n_states * self.n_actions)
        for i, x in self._e.items():
            flat[i] = x
        return flat.reshape(1, self.n_states, self.n_actions)

    @property
    def counts(self) -> np.ndarray:
        """Memorize's tallies as a dense (1, S, A, S) array, made on demand: for tests and
        diagnostics only (it is S²·A·8 bytes; the learner itself never holds it)."""
        S, A = self.n_states, self.n_actions
        flat = np.zeros(S * A * S, dtype=np.int64)
        for i, c in self._counts.items():
            flat[i] = c
        return flat.reshape(1, S, A, S)

    @property
    def ml(self) -> np.ndarray:
        return np.array(self._ml, dtype=np.int64).reshape(1, self.n_states, self.n_actions)

    @property
    def hits(self) -> np.ndarray:
        return np.array([self._t], dtype=np.int64)

    @property
    def tries(self) -> np.ndarray:
        return np.array([self._T], dtype=np.int64)

    @property
    def confidence(self) -> np.ndarray:
        return np.array([self._conf])

    # -- Algorithm 1 (observe comes from Algorithm1Step) ----------------------------------
    def _propose(self, episode: int, n: int) -> list[Proposal]:
        return [Proposal(episode, n, self.k, self._choose(n), self._conf)]

    def _record(self, fb: Feedback) -> int:
        n = fb.step
        if n == 0:  # lines 4-7 (and the slave's t, T)
            self.episode = fb.episode
            self._e.clear()
            self._states, self._actions, self._rewards = [fb.state], [], [0.0]
            self._n, self._trim_at = 0, self.TRIM_EVERY
            if self.opt.confidence_scope == "episode":
                self._t = self._T = 0
                self._conf = 0.0
                if self._window is not None:
                    self._window.clear()
            return 0
        check_next(fb, self.episode, self._n)
        self._n = n
        self._actions.append(fb.action)  # a_{n-1}, executed by the master
        self._rewards.append(fb.reward)  # r_n
        self._states.append(fb.state)  # s_n
        if n >= self._trim_at:
            self._trim(n)
        return n

    def _trim(self, n: int) -> None:
        """Cut the history back to what steps n and n+1 read (see the module docstring),
        and drop the traces that decayed to exactly 0.0: each would add αδ·0.0 = ±0.0 to
        Q, which leaves Q's bits as they are (Q is never -0.0), and stays 0.0 until lines
        12-13 set it again (the e property reads an absent trace as 0.0)."""
        del self._states[:-3]
        del self._rewards[:-2]
        del self._actions[: -self._keep]
        self._e = {i: x for i, x in self._e.items() if x}
        self._trim_at = n + self.TRIM_EVERY

    def _trace_update(self, s: int, at: int, delta: float) -> None:
        """Lines 12-20: decay, clear the other actions of s, set (s, a) to 1, Q += αδe."""
        e, gl, A = self._e, self._gl, self.n_actions
        for i in e:
            e[i] *= gl  # line 17 (s' != s)
        if self.opt.clear_traces:
            for i in range(s * A, s * A + A):  # lines 14-15
                e.pop(i, None)
        e[at] = 1.0  # lines 12-13
        ad, Q = self.opt.alpha * delta, self._Q
        for i, x in e.items():  # lines 19-20
            Q[i] += ad * x

    def _learn(self, n: int) -> None:
        """Lines 11-21 and the confidence update, once n >= k + 2 (line 10)."""
        k = self.k
        if n < k + 2:
            return
        o, A, Q = self.opt, self.n_actions, self._Q
        states, actions = self._states, self._actions
        s2, s1, s0 = states[-3], states[-2], states[-1]
        at2 = s2 * A + actions[-k - 2]  # (s_{n-2}, a_{n-k-2})
        at1 = s1 * A + actions[-k - 1]  # (s_{n-1}, a_{n-k-1})
        # Line 18, read before the trace update changes nothing in Q (as in DSarsaBank).
        delta = self._rewards[-2] + o.gamma * Q[at1] - Q[at2]
        self._trace_update(s2, at2, delta)
        if not o.predict:
            return
        guess = self._ml[at1]  # ŝ_n = Predict(s_{n-1}, {a_{n-k-1}})
        hit = guess == s0
        self._t += hit  # if ŝ_n = s_n then t <- t + 1
        self._T += 1  # T <- T + 1
        if self._window is not None:
            self._window.append(hit)
            self._conf = sum(self._window) / min(self._T, o.confidence_window)  # the window's maxlen
        else:
            self._conf = self._t / self._T  # conf_n <- t / T
        counts, row = self._counts, at1 * self.n_states  # line 21: Memorize
        c_new = counts.get(row + s0, 0) + 1
        counts[row + s0] = c_new
        c_old = counts.get(row + guess, 0)  # c_new itself if guess is s0
        if c_new > c_old or (c_new == c_old and s0 < guess):
            self._ml[at1] = s0

    def _learn_greedy_warmup(self, n: int) -> None:
        """_learn with warmup_bootstrap="greedy" (a diagnostic, not the paper's): while
        k+2 <= n < 2k+3, line 18 reads max_a Q(s_{n-1}, a) in place of Q(s_{n-1}, a_{n-k-1}),
        which keeps only the update's own change afterwards (DSarsaBank's float operations)."""
        k = self.k
        if not k + 2 <= n < 2 * k + 3:
            return Slave._learn(self, n)
        A, Q = self.n_actions, self._Q
        s1 = self._states[-2]
        at1 = s1 * A + self._actions[-k - 1]  # (s_{n-1}, a_{n-k-1})
        held, best = Q[at1], max(Q[s1 * A : s1 * A + A])
        Q[at1] = best  # line 18 reads Q(s_{n-1}, a_{n-k-1})
        Slave._learn(self, n)
        Q[at1] += held - best  # keep the update's own change

    def _terminal(self, n: int) -> None:
        """The final transition into a terminal s_n: δ = r_n - Q(s_{n-1}, a_{n-k-1})."""
        k = self.k
        if n < k + 1:
            return
        s1 = self._states[-2]
        at = s1 * self.n_actions + self._actions[-k - 1]
        self._trace_update(s1, at, self._rewards[-1] - self._Q[at])

    def predicted_state(self, n: int) -> int:
        """ŝ_{n+k} = Predict(s_n, {a_{n-k}, ..., a_{n-1}}) (line 22), or s_n where the slave
        does not predict yet (line 25); n is the step last observed."""
        if n != self._n:
            raise ValueError(f"predicted_state: the history holds step {self._n}, not {n}")
        return self._predict(n)

    def _predict(self, n: int) -> int:
        s = self._states[-1]
        k, A, o = self.k, self.n_actions, self.opt
        if o.predict and k and (n >= k + 2 or o.early_predict):
            ml = self._ml
            for a in self._actions[-k:]:  # the pending a_{max(0,n-k)..n-1}
                s = ml[s * A + a]
        return s

    def predicted_states(self, n: int) -> np.ndarray:
        return np.array([self.predicted_state(n)])

    def _choose(self, n: int) -> int:
        """Lines 22-25, slave form: the proposal â from Q(ŝ_{n+k}, ·) or Q(s_n, ·) (one
        selection for lines 8 and 25 at n = 0, as in DSarsaBank)."""
        s, A = self._predict(n), self.n_actions
        u0, u1 = self._uniforms.next_one()
        return self.opt.policy.select_one(self._Q[s * A : s * A + A], u0, u1)
