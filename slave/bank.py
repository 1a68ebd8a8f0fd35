"""dSARSA(λ)k slaves (Algorithm 1 with the slave changes of section 4), as stacked arrays.

A bank holds one or more slaves, each assuming its own delay k. All of them see the same
Feedback stream, so the history of states, executed actions and rewards is shared and a
slave's k is only an offset into it: the bank runs every slave with a handful of numpy
operations per step. A bank of one is a single learner; a bank of kmax+1 is the whole
slave side of dSARSA(λ)X in one process. Tests hold the two equal, slave for slave.

Only the history Algorithm 1 still reads is kept (s_{n-2..n}, r_{n-1..n} and
a_{n-kmax-2..n-1}, cut back every TRIM_EVERY steps), so one endless episode (the cliff)
runs in bounded memory.

The model is sparse: Memorize keeps only the successors seen, with their counts (one dict
over the flat (slave, s, a, s') index), and the arg-max successor ml incrementally, so
Memorize costs O(K) and Predict O(k) look-ups per slave, whatever S is. The traces are a
K x S x A array in a small bank (K·S·A <= SPARSE_TRACES): every step decays all of it and
adds αδe to all of Q, which numpy does in a few calls. A larger bank keeps only its live
traces: the (slave, s, a) set since the episode's start, with their values (every other
trace is 0.0), and drops the ones that reached exactly 0.0 (cleared, or underflowed) when
the list fills up. That is exact, bit for bit: the same products on the same entries, and
where the dense form adds αδ·0.0 = ±0.0 to Q, Q keeps its bits (Q is never -0.0 and αδ is
finite). A step then costs O(K·A + live traces), the episode's reset O(live traces).

Variants, all on the same code:
  * dSARSA(λ)k        predict=True,  clear_traces=True
  * Sarsa(λ)          dSARSA(λ)k with k = 0 (the paper, section 5 (1))
  * Schuitema dSARSA(λ)  predict=False (line 23 reads Q(s_n, a)), clear_traces=False:
                      the footnote's "subtle difference" in lines 13-17 read as plain
                      replacing traces, without clearing the other actions (our reading).
"""

from __future__ import annotations

from bisect import bisect_left, bisect_right
from dataclasses import dataclass

import numpy as np

from dsarsa.common.errors import require
from dsarsa.common.messages import NO_ACTION, Feedback, Proposal
from dsarsa.slave.policies import Policy, UniformStream


@dataclass(frozen=True)
class LearnerOptions:
    """The paper's inputs to Algorithm 1 plus the choices it leaves open."""

    alpha: float
    gamma: float
    lam: float
    policy: Policy
    #: act on Q(ŝ_{n+k}, ·) (dSARSA(λ)k) rather than on Q(s_n, ·) (Schuitema's dSARSA(λ)).
    predict: bool = True
    #: lines 14-15: clear the traces of the other actions of s_{n-2}.
    clear_traces: bool = True
    #: reset t and T every episode ("insert before line 9"), or keep them for the run.
    confidence_scope: str = "episode"
    #: if > 0, confidence is the hit rate over the last W predictions (forgetting).
    confidence_window: int = 0
    #: predict from step 0 when the pending actions are known (the `hold` prefill).
    early_predict: bool = False
    #: learn the episode's last transitions when it terminates (Algorithm 1 never does).
    terminal_update: bool = True
    #: "sarsa" (the paper): line 18 bootstraps on Q(s_{n-1}, a_{n-k-1}) at every step.
    #: "greedy" is a labelled diagnostic counterfactual, NOT the paper's algorithm: in the
    #: Sarsa updates whose bootstrapped action a_{n-k-1} was chosen in the warm-up (by line
    #: 25 on Q(s_n), not for the state it met), i.e. k+2 <= n < 2k+3, line 18's target
    #: uses max_a Q(s_{n-1}, a) instead. Memorize still sees the executed action.
    warmup_bootstrap: str = "sarsa"

    def __post_init__(self) -> None:
        require(0 < self.alpha <= 1, f"--alpha must be in (0, 1], got {self.alpha}")
        require(0 <= self.gamma <= 1, f"--gamma must be in [0, 1], got {self.gamma}")
        require(0 <= self.lam <= 1, f"--lam must be in [0, 1], got {self.lam}")
        require(
            self.confidence_scope in ("episode", "run"),
            f"--confidence-scope must be episode or run, got {self.confidence_scope!r}",
        )
        require(self.confidence_window >= 0, f"--confidence-window must be >= 0, got {self.confidence_window}")
        require(
            self.warmup_bootstrap in ("sarsa", "greedy"),
            f"warmup_bootstrap must be 'sarsa' (the paper) or 'greedy' (a diagnostic), got {self.warmup_bootstrap!r}",
        )


def check_next(fb: Feedback, episode: int, last: int) -> None:
    """Refuse a Feedback that is not step `last` + 1 of `episode` with an executed action:
    a slave's history grows by one step per Feedback, in order (lines 4-7 start it at step 0)."""
    if fb.episode != episode or fb.step != last + 1 or fb.action == NO_ACTION:
        raise ValueError(
            f"feedback out of order: episode {fb.episode} step {fb.step}, expected episode {episode} step {last + 1}"
        )


class Algorithm1Step:
    """One step of a slave's Algorithm 1, in the order both learner forms share: record
    the feedback, learn (lines 10-21), and propose (lines 22-25), or at an episode's end
    make the terminal update instead of proposing."""

    opt: LearnerOptions

    def _record(self, fb: Feedback) -> int:
        raise NotImplementedError

    def _learn(self, n: int) -> None:
        raise NotImplementedError

    def _terminal(self, n: int) -> None:
        raise NotImplementedError

    def _propose(self, episode: int, n: int) -> list[Proposal]:
        raise NotImplementedError

    def observe(self, fb: Feedback) -> list[Proposal]:
        """Take step n's feedback; return each slave's proposal (none on an episode's end)."""
        n = self._record(fb)
        if fb.last:
            if self.opt.terminal_update:
                self._learn(n)
                if fb.done:
                    self._terminal(n)
            return []
        self._learn(n)
        return self._propose(fb.episode, n)


class DSarsaBank(Algorithm1Step):
    """A stack of dSARSA(λ)k slaves with delays `ks` (strictly increasing)."""

    #: how often the history lists are cut back to what Algorithm 1 still reads.
    TRIM_EVERY = 64
    #: K·S·A above which the bank touches only its live traces (see the module docstring).
    #: Measured (tests/bench/bench_scale.py --crossover): dense and sparse cross near
    #: K·S·A = 40,000 at kmax 15 and 20,000 at kmax 5 on open mazes.
    SPARSE_TRACES = 32768
    #: the live list's first size, per slave (it grows as needed).
    LIVE_START = 64

    def __init__(
        self, n_states: int, n_actions: int, ks: list[int], options: LearnerOptions, rngs: list[np.random.Generator]
    ):
        ks = [int(k) for k in ks]
        require(len(ks) >= 1 and all(k >= 0 for k in ks), f"slave delays must be >= 0, got {ks}")
        require(ks == sorted(set(ks)), f"slave delays must be strictly increasing, got {ks}")
        require(len(rngs) == len(ks), "one Generator per slave")
        self.n_states, self.n_actions = n_states, n_actions
        self.ks = ks
        self.opt = options
        K, S, A = len(ks), n_states, n_actions
        self._k = np.array(ks, dtype=np.int64)
        self._rows = np.arange(K)
        self.Q = np.zeros((K, S, A))  # lines 1-3
        # The traces: dense, or (a large bank) only the live ones (see the module docstring).
        self.sparse_traces = K * S * A > self.SPARSE_TRACES
        if self.sparse_traces:
            cap = self.LIVE_START * K
            self._live = np.empty(cap, dtype=np.int64)  # flat (slave, s, a) of each live trace
            self._lv = np.empty(cap)  # its value
            self._lrow = np.empty(cap, dtype=np.int64)  # its slave
            self._nlive = 0
            self._pos = np.full(K * S * A, -1, dtype=np.int64)  # where a pair is live, or -1
            self._arange_a = np.arange(A)
            self._traces, self._add_q, self._reset_traces = (  # type: ignore[method-assign]  # the sparse forms, bound once per bank
                self._traces_sparse,
                self._add_q_sparse,
                self._reset_traces_sparse,
            )
        else:
            self._e = np.zeros((K, S, A))
            self._ef = self._e.reshape(-1)
        # Memorize's tallies of the successors seen, at the flat (slave, s, a, s') index;
        # an absent key is a zero count (sparse: no K x S x A x S table).
        self._counts: dict[int, int] = {}
        # Most likely successor of (s, a). Unseen pairs predict s itself (our choice, the
        # paper is silent); ties in P̂ go to the lowest state index (our choice).
        self.ml = np.broadcast_to(np.arange(S)[None, :, None], (K, S, A)).copy()
        states = list(range(S))  # one int object per state, shared
        self._ml_list = [[[s] * A for s in states] for _ in range(K)]  # mirror for rollouts
        self.hits = np.zeros(K, dtype=np.int64)  # t
        self.tries = np.zeros(K, dtype=np.int64)  # T
        self._window = np.zeros((K, options.confidence_window), dtype=bool) if options.confidence_window else None
        self._uniforms = UniformStream(rngs)
        self._gl = options.gamma * options.lam
        # The tails of the episode's history, each ending at the last step n observed.
        self._states: list[int] = []  # ..., s_{n-1}, s_n
        self._actions: list[int] = []  # ..., a_{n-2}, a_{n-1}
        self._rewards: list[float] = []  # ..., r_{n-1}, r_n
        self._keep = ks[-1] + 2  # a_{n-kmax-2}, ..., a_{n-1}
        self._n = -1  # the last step observed
        self._trim_at = self.TRIM_EVERY
        # _actions as a numpy array for `take`: both hold a_j at index j - _off.
        self._acts = np.zeros(self._keep + self.TRIM_EVERY, dtype=np.int64)
        self._off = 0
        self.episode = -1
        # Flat views and per-slave offsets: one `take` beats three-array fancy indexing.
        self._Qf, self._mlf = self.Q.reshape(-1), self.ml.reshape(-1)
        self._base = self._rows * (S * A)
        self._minus_k = -self._k
        self._conf = np.zeros(K)
        if options.warmup_bootstrap == "greedy":  # chosen once: the paper's rule pays nothing
            self._learn = self._learn_greedy_warmup  # type: ignore[method-assign]  # bound once per instance

    # -- public ----------------------------------------------------------------------
    @property
    def counts(self) -> np.ndarray:
        """Memorize's tallies as a dense (K, S, A, S) array, made on demand: for tests and
        diagnostics only (it is K·S²·A·8 bytes; the bank itself never holds it)."""
        K, S, A = len(self.ks), self.n_states, self.n_actions
        flat = np.zeros(K * S * A * S, dtype=np.int64)
        for i, c in self._counts.items():
            flat[i] = c
        return flat.reshape(K, S, A, S)

    @property
    def e(self) -> np.ndarray:
        """The eligibility traces, (K, S, A): the array itself, or (sparse) made on demand."""
        if not self.sparse_traces:
            return self._e
        flat = np.zeros(self.Q.size)
        n = self._nlive
        flat[self._live[:n]] = self._lv[:n]
        return flat.reshape(self.Q.shape)

    @property
    def confidence(self) -> np.ndarray:
        """conf_n = t / T for every slave (0 before its first prediction)."""
        return self._conf.copy()

    def _update_confidence(self, m: int) -> None:
        if self._window is not None:
            n = np.minimum(self.tries[:m], self._window.shape[1])
            self._conf[:m] = self._window[:m].sum(axis=1) / n
        else:
            self._conf[:m] = self.hits[:m] / self.tries[:m]  # conf_n <- t / T

    def _propose(self, episode: int, n: int) -> list[Proposal]:
        actions = self._choose(n)
        conf = self._conf.tolist()
        return [Proposal(episode, n, k, a, c) for k, a, c in zip(self.ks, actions.tolist(), conf)]

    # -- steps of Algorithm 1 ---------------------------------------------------------
    def _record(self, fb: Feedback) -> int:
        n = fb.step
        if n == 0:  # lines 4-7 (and the slave's t, T)
            self.episode = fb.episode
            self._reset_traces()
            self._states, self._actions, self._rewards = [fb.state], [], [0.0]
            self._n, self._trim_at, self._off = 0, self.TRIM_EVERY, 0
            if self.opt.confidence_scope == "episode":
                self.hits.fill(0)
                self.tries.fill(0)
                self._conf.fill(0.0)
                if self._window is not None:
                    self._window.fill(False)
            return 0
        check_next(fb, self.episode, self._n)
        self._n = n
        self._acts[n - 1 - self._off] = fb.action  # a_{n-1}, executed by the master
        self._actions.append(fb.action)
        self._rewards.append(fb.reward)  # r_n
        self._states.append(fb.state)  # s_n
        if n >= self._trim_at:
            self._trim(n)
        return n

    def _trim(self, n: int) -> None:
        """Cut the history back to what steps n and n+1 read."""
        del self._states[:-3]
        del self._rewards[:-2]
        del self._actions[: -self._keep]
        off, self._off = self._off, max(0, n - self._keep)  # _actions[0] is a_{_off}
        self._acts[: n - self._off] = self._acts[self._off - off : n - off].copy()
        self._trim_at = n + self.TRIM_EVERY

    def _active(self, n: int) -> int:
        """How many slaves (a prefix, as ks is sorted) have n >= k + 2 (line 10)."""
        return bisect_right(self.ks, n - 2)

    def _learn(self, n: int) -> None:
        """Lines 11-21 and the confidence update, for every slave with n >= k + 2."""
        m = self._active(n)
        if m == 0:
            return
        o = self.opt
        A = self.n_actions
        whole = m == len(self.ks)
        base = self._base if whole else self._base[:m]
        states = self._states
        s2, s1, s0 = states[-3], states[-2], states[-1]
        at = (self._minus_k if whole else self._minus_k[:m]) + (n - 2 - self._off)
        b = self._acts.take(at)  # a_{n-k-2}
        c = self._acts.take(at + 1)  # a_{n-k-1}
        at2 = base + s2 * A + b  # flat index of (s_{n-2}, a_{n-k-2})
        at1 = base + s1 * A + c  # flat index of (s_{n-1}, a_{n-k-1})
        self._traces(m, s2, at2)  # lines 12-17
        Qf = self._Qf
        delta = self._rewards[-2] + o.gamma * Qf.take(at1) - Qf.take(at2)  # line 18
        self._add_q(m, o.alpha * delta)  # lines 19-20
        if not o.predict:
            return
        guess = self._mlf.take(at1)  # ŝ_n = Predict(s_{n-1}, {a_{n-k-1}})
        hit = guess == s0
        self.hits[:m] += hit  # if ŝ_n = s_n then t <- t + 1
        self.tries[:m] += 1  # T <- T + 1
        if self._window is not None:
            self._window[:m] = np.roll(self._window[:m], -1, axis=1)
            self._window[:m, -1] = hit
        self._update_confidence(m)  # conf_n <- t / T
        self._memorize(at1, guess, s0)  # line 21

    def _learn_greedy_warmup(self, n: int) -> None:
        """_learn with warmup_bootstrap="greedy" (a diagnostic, not the paper's): for the
        slaves with k+2 <= n < 2k+3, line 18 reads max_a Q(s_{n-1}, a) in place of
        Q(s_{n-1}, a_{n-k-1}), which keeps only the update's own change afterwards."""
        m = self._active(n)
        lo = bisect_left(self.ks, (n - 1) // 2)  # n < 2k + 3
        if lo >= m:
            return DSarsaBank._learn(self, n)
        rows, k = self._rows[lo:m], self._k[lo:m]
        s1 = self._states[-2]
        c = self._acts[n - k - 1 - self._off]  # a_{n-k-1}
        held, best = self.Q[rows, s1, c], self.Q[rows, s1].max(axis=1)
        self.Q[rows, s1, c] = best  # line 18 reads Q(s_{n-1}, a_{n-k-1})
        DSarsaBank._learn(self, n)
        self.Q[rows, s1, c] += held - best  # keep the update's own change

    def _memorize(self, at: np.ndarray, old: np.ndarray, s_next: int) -> None:
        """Memorize(s, a, s') for each slave's (s, a) at flat index `at`, keeping the
        arg-max successor `ml` current (ties to the lowest state); `old` is its value
        before. Two dict look-ups per slave, whatever S is."""
        counts, S, A = self._counts, self.n_states, self.n_actions
        for flat, o in zip(at.tolist(), old.tolist()):
            row = flat * S
            c_new = counts.get(row + s_next, 0) + 1
            counts[row + s_next] = c_new
            c_old = counts.get(row + o, 0)  # c_new itself if o is s_next
            if c_new > c_old or (c_new == c_old and s_next < o):
                self._mlf[flat] = s_next
                i, rest = divmod(flat, S * A)
                self._ml_list[i][rest // A][rest % A] = s_next

    def _terminal(self, n: int) -> None:
        """The final transition into a terminal s_n: δ = r_n - Q(s_{n-1}, a_{n-k-1})."""
        m = bisect_right(self.ks, n - 1)  # n >= k + 1
        if m == 0:
            return
        k = self._k[:m]
        s1 = self._states[-2]
        c = self._acts[n - k - 1 - self._off]  # a_{n-k-1}
        at = self._base[:m] + s1 * self.n_actions + c  # flat index of (s_{n-1}, a_{n-k-1})
        self._traces(m, s1, at)
        delta = self._rewards[-1] - self._Qf.take(at)
        self._add_q(m, self.opt.alpha * delta)

    # -- the traces: lines 12-17 and 19-20, dense or on the live entries only ---------------
    def _traces(self, m: int, s: int, at: np.ndarray) -> None:
        """Decay the first m slaves' traces (line 17), clear the other actions of s (lines
        14-15) and set each slave's (s, a) at flat index `at` to 1 (lines 12-13)."""
        e = self._e[:m]
        e *= self._gl
        if self.opt.clear_traces:
            e[:, s, :] = 0.0
        self._ef[at] = 1.0

    def _add_q(self, m: int, ad: np.ndarray) -> None:
        """Q += αδe for the first m slaves (lines 19-20); `ad` is each one's αδ."""
        self.Q[:m] += ad[:, None, None] * self._e[:m]

    def _reset_traces(self) -> None:
        self._e.fill(0.0)

    # Sparse: the live traces are the first _nlive entries of _live (where), _lv (value)
    # and _lrow (whose); _pos maps a flat index to its entry. Only slaves that learned this
    # episode have live traces, and they are a prefix within m, so the others' traces are
    # 0.0 as in the dense form.
    def _traces_sparse(self, m: int, s: int, at: np.ndarray) -> None:
        n, lv, pos = self._nlive, self._lv, self._pos
        lv[:n] *= self._gl  # line 17, on the live traces
        if self.opt.clear_traces:  # lines 14-15
            where = pos.take((self._base[:m] + s * self.n_actions)[:, None] + self._arange_a)
            lv[where[where >= 0]] = 0.0
        where = pos.take(at)  # lines 12-13
        lv[where[where >= 0]] = 1.0
        new = at[where < 0]
        if new.size:
            self._admit(new)

    def _admit(self, new: np.ndarray) -> None:
        """Make the flat indices `new` live with the value 1.0: first, when the list is
        full, drop the entries that are 0.0, and grow it if it is still half full."""
        n, k = self._nlive, new.size
        if n + k > self._live.size:
            keep = self._lv[:n] != 0.0
            self._pos[self._live[:n][~keep]] = -1
            live, lv, lrow = self._live[:n][keep], self._lv[:n][keep], self._lrow[:n][keep]
            n = live.size
            if 2 * (n + k) > self._live.size:
                cap = 2 * (n + k)
                self._live, self._lv = np.empty(cap, dtype=np.int64), np.empty(cap)
                self._lrow = np.empty(cap, dtype=np.int64)
            self._live[:n], self._lv[:n], self._lrow[:n] = live, lv, lrow
            self._pos[live] = np.arange(n)
        self._live[n : n + k] = new
        self._lv[n : n + k] = 1.0
        self._lrow[n : n + k] = new // self.Q[0].size
        self._pos[new] = np.arange(n, n + k)
        self._nlive = n + k

    def _add_q_sparse(self, m: int, ad: np.ndarray) -> None:
        n = self._nlive
        if n:
            if m < len(self.ks):  # the others have no live trace: αδ = 0 adds 0
                ad = np.concatenate((ad, np.zeros(len(self.ks) - m)))
            live, Qf = self._live[:n], self._Qf
            Qf.put(live, Qf.take(live) + ad.take(self._lrow[:n]) * self._lv[:n])

    def _reset_traces_sparse(self) -> None:
        self._pos[self._live[: self._nlive]] = -1
        self._nlive = 0

    def predicted_states(self, n: int) -> np.ndarray:
        """ŝ_{n+k} = Predict(s_n, {a_{n-k}, ..., a_{n-1}}) per slave (line 22), or s_n where
        the slave does not predict yet (line 25); n is the step last observed."""
        if n != self._n:
            raise ValueError(f"predicted_states: the history holds step {self._n}, not {n}")
        return self._predict(n)

    def _predict(self, n: int) -> np.ndarray:
        s_now = self._states[-1]
        out = [s_now] * len(self.ks)
        if not self.opt.predict:
            return np.array(out)
        acts = self._actions
        for i, k in enumerate(self.ks):
            if k == 0:
                continue
            if n < k + 2 and not self.opt.early_predict:
                break  # ks sorted: the rest wait too
            table = self._ml_list[i]
            s = s_now
            for a in acts[-k:]:  # the pending a_{max(0,n-k)..n-1}
                s = table[s][a]
            out[i] = s
        return np.array(out)

    def _choose(self, n: int) -> np.ndarray:
        """Lines 22-25, slave form: each slave's proposal â from Q(ŝ_{n+k}, ·) or Q(s_n, ·).

        Line 8 and line 25 at n = 0 both select a_0; we read them as one selection, one draw.
        """
        s_hat = self._predict(n)
        q = self.Q[self._rows, s_hat]
        return self.opt.policy.select(q, self._uniforms.next())
