"""dSARSA(λ)k slaves (Algorithm 1 with the slave changes of section 4), as one bank.

A bank holds one or more slaves, each assuming its own delay k. All of them see the same
Feedback stream, so the history of states, executed actions and rewards is shared and a
slave's k is only an offset into it. A bank of one is a single learner (each slave
process of the service runs one); a bank of kmax+1 is the whole slave side of dSARSA(λ)X
in one process. Its arithmetic is slave/kernel.py, the one implementation of Algorithm
1's step, which runs interpreted on Python lists or compiled by numba on numpy arrays
(`compiled=`): the two give the same bits.

Memory is bounded whatever the run's length: the history is a ring of the last H steps
(H >= kmax + 3), the traces are the live ones only, and the model keeps only the
successors seen, with their counts, and the arg-max successor ml of each pair, kept
incrementally: Memorize and each step of Predict cost O(1) per slave, whatever S is. A
step costs O(K·A + live traces + Σk). The live traces are those set since the episode's
start, less those that reached exactly 0.0 (cleared, or underflowed) when the list last
filled up.

Variants, all on the same code:
  * dSARSA(λ)k        predict=True,  clear_traces=True
  * Sarsa(λ)          dSARSA(λ)k with k = 0 (the paper, section 5 (1))
  * Schuitema dSARSA(λ)  predict=False (line 23 reads Q(s_n, a)), clear_traces=False:
                      the footnote's "subtle difference" in lines 13-17 read as plain
                      replacing traces, without clearing the other actions (our reading).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dsarsa.common.errors import require
from dsarsa.common.messages import NO_ACTION, Feedback, Proposals
from dsarsa.common.seeding import generator
from dsarsa.slave import kernel as K_
from dsarsa.slave.compiled import load
from dsarsa.slave.policies import Policy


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


#: The kernel's policy code of each Policy kind.
POLICY_CODES = {"greedy": K_.GREEDY, "softmax": K_.SOFTMAX, "egreedy": K_.EGREEDY}


class DSarsaBank:
    """A stack of dSARSA(λ)k slaves with delays `ks` (strictly increasing), one Generator
    each; `compiled` runs the kernel compiled (numpy buffers) rather than interpreted
    (Python lists)."""

    #: uniforms drawn at once from each slave's Generator (the block does not change them).
    BLOCK = 512
    #: the live-trace list's first size, per slave (it grows as needed).
    LIVE_START = 64
    #: the counts table's first size, per slave (it grows as needed).
    COUNTS_START = 64

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        ks: list[int],
        options: LearnerOptions,
        rngs: list[np.random.Generator],
        compiled: bool = True,
    ):
        ks = [int(k) for k in ks]
        require(len(ks) >= 1 and all(k >= 0 for k in ks), f"slave delays must be >= 0, got {ks}")
        require(ks == sorted(set(ks)), f"slave delays must be strictly increasing, got {ks}")
        require(len(rngs) == len(ks), "one Generator per slave")
        self.n_states, self.n_actions, self.ks, self.opt, self.rngs = n_states, n_actions, ks, options, rngs
        fast = load() if compiled else None
        self.compiled = fast is not None
        self._kernel: Any = fast if fast is not None else K_
        K, S, A, W, B = len(ks), n_states, n_actions, options.confidence_window, self.BLOCK
        H = 4
        while H < ks[-1] + 3:
            H *= 2
        ks_at, hits, tries, wsum, self._out, sr, ar, win, st_size = K_.int_layout(K, H, W)
        self._conf, rr, ad, dif, cum, fs_size = K_.float_layout(K, H, A)
        self._Q = self._buf(K * S * A, 0.0)  # lines 1-3
        # Unseen pairs predict s itself (our choice, the paper is silent); ties in P̂ go to
        # the lowest state index (our choice).
        own = [s for s in range(S) for _ in range(A)] * K  # ml(i, s, a) = s
        self._ml = np.array(own, dtype=np.int64) if self.compiled else own
        self._pos = self._buf(K * S * A, -1)
        self._live, self._lv = self._buf(self.LIVE_START * K, 0), self._buf(self.LIVE_START * K, 0.0)
        self._lsl = self._buf(self.LIVE_START * K, 0)  # the slave of each live trace
        size = 2
        while size < self.COUNTS_START * K:  # a power of two: the table's slots are hash & (size - 1)
            size *= 2
        self._hk, self._hv = self._buf(size, K_.EMPTY), self._buf(size, 0)
        st = self._st = self._buf(st_size, 0)
        st[K_.K_], st[K_.S_], st[K_.A_], st[K_.H_], st[K_.W_], st[K_.B_] = K, S, A, H, W, B
        st[K_.KS], st[K_.HITS], st[K_.TRIES], st[K_.WSUM], st[K_.OUT] = ks_at, hits, tries, wsum, self._out
        st[K_.SR], st[K_.AR], st[K_.WIN] = sr, ar, win
        st[K_.CONF], st[K_.RR], st[K_.AD], st[K_.DIF], st[K_.CUM] = self._conf, rr, ad, dif, cum
        st[K_.UPOS] = B  # the first proposal draws the first block
        st[K_.POLICY] = POLICY_CODES[options.policy.kind]
        st[K_.FLAGS] = (
            K_.PREDICT * options.predict
            | K_.CLEAR * options.clear_traces
            | K_.EARLY * options.early_predict
            | K_.TERMINAL * options.terminal_update
            | K_.GREEDY_WARMUP * (options.warmup_bootstrap == "greedy")
            | K_.SCOPE_EPISODE * (options.confidence_scope == "episode")
        )
        for i, k in enumerate(ks):
            st[ks_at + i] = k
        fs = self._fs = self._buf(fs_size, 0.0)
        # Python floats: a numpy float32 option would otherwise make the interpreted lists float32.
        fs[K_.ALPHA], fs[K_.GAMMA], fs[K_.PARAM] = (
            float(options.alpha),
            float(options.gamma),
            float(options.policy.param),
        )
        fs[K_.GL] = float(options.gamma) * float(options.lam)
        self._U = self._buf(K * B * 2, 0.0)
        self._n = -1  # the last step observed
        self.episode = -1
        self._observe = self._kernel.observe
        self._bind()

    def _buf(self, n: int, fill: float | int) -> Any:
        """A buffer of the kernel's mode: a numpy array compiled, a list interpreted."""
        if self.compiled:
            return np.full(n, fill, dtype=np.float64 if isinstance(fill, float) else np.int64)
        return [fill] * n

    # -- Algorithm 1 -----------------------------------------------------------------------
    def observe(self, fb: Feedback) -> Proposals:
        """Take step n's feedback; return each slave's proposal (none on an episode's end)."""
        n = fb.step
        if n == 0:  # lines 4-7
            self.episode = fb.episode
        elif fb.episode != self.episode or n != self._n + 1 or not 0 <= fb.action < self.n_actions:
            check_next(fb, self.episode, self._n)  # raises if out of order
            raise ValueError(f"feedback action must be in [0, {self.n_actions}), got {fb.action!r}")
        if not 0 <= fb.state < self.n_states:  # the compiled kernel does not check its indices
            raise ValueError(f"feedback state must be in [0, {self.n_states}), got {fb.state!r}")
        self._n = n
        done = fb.done
        last = done or fb.truncated
        reward = float(fb.reward)
        r = self._observe(*self._args, n, fb.action, reward, fb.state, last, done)
        while r >= K_.NEED_ROOM:
            self._make_room(r)
            r = self._observe(*self._args, n, fb.action, reward, fb.state, last, done)
        if r == K_.NO_PROPOSAL:
            return Proposals(fb.episode, n, (), [], [])
        if self.compiled:
            return Proposals(fb.episode, n, self.ks, self._actions.tolist(), self._confidences.tolist())
        return Proposals(
            fb.episode,
            n,
            self.ks,
            self._st[self._out : self._out + len(self.ks)],
            self._fs[self._conf : self._conf + len(self.ks)],
        )

    def _bind(self) -> None:
        """The kernel's buffers as observe passes them (again after any of them grows)."""
        self._args = (
            self._Q,
            self._ml,
            self._pos,
            self._live,
            self._lv,
            self._lsl,
            self._hk,
            self._hv,
            self._st,
            self._fs,
            self._U,
        )
        if self.compiled:  # views: observe reads this step's proposals through them
            K = len(self.ks)
            self._actions = self._st[self._out : self._out + K]
            self._confidences = self._fs[self._conf : self._conf + K]

    def _make_room(self, need: int) -> None:
        """What observe asked for: the next block of uniforms, or room for this step's new
        live traces and counts."""
        K = len(self.ks)
        st = self._st
        if need == K_.NEED_UNIFORMS:
            B = self.BLOCK
            for i, rng in enumerate(self.rngs):
                block = rng.random((B, 2)).ravel()
                self._U[i * B * 2 : (i + 1) * B * 2] = block if self.compiled else block.tolist()
            st[K_.UPOS] = 0
            return
        if st[K_.NLIVE] + 2 * K > len(self._live):
            self._kernel.compact(self._pos, self._live, self._lv, self._lsl, st)
            n = int(st[K_.NLIVE])
            if 2 * (n + 2 * K) > len(self._live):
                cap = 2 * (n + 2 * K)
                self._live = self._grown(self._live, cap, 0)
                self._lv = self._grown(self._lv, cap, 0.0)
                self._lsl = self._grown(self._lsl, cap, 0)
        if 2 * (st[K_.HSIZE] + K) > len(self._hk):
            size = len(self._hk)
            while 2 * (st[K_.HSIZE] + K) > size // 2:
                size *= 2
            hk, hv = self._buf(size, K_.EMPTY), self._buf(size, 0)
            self._kernel.rehash(self._hk, self._hv, hk, hv)
            self._hk, self._hv = hk, hv
        self._bind()

    def _grown(self, buf: Any, cap: int, fill: float | int) -> Any:
        """`buf`, lengthened to `cap` entries (the new ones `fill`)."""
        grown = self._buf(cap, fill)
        grown[: len(buf)] = buf
        return grown

    # -- the tables, for tests and diagnostics (made on demand) -----------------------------
    @property
    def _shape(self) -> tuple[int, int, int]:
        return len(self.ks), self.n_states, self.n_actions

    @property
    def Q(self) -> np.ndarray:
        """The action values, (K, S, A)."""
        return np.asarray(self._Q, dtype=np.float64).reshape(self._shape)

    @property
    def ml(self) -> np.ndarray:
        """The most likely successor of each (slave, s, a), (K, S, A)."""
        return np.asarray(self._ml, dtype=np.int64).reshape(self._shape)

    @property
    def e(self) -> np.ndarray:
        """The eligibility traces, (K, S, A) (the live ones; every other trace is 0.0)."""
        flat = np.zeros(len(self._Q))
        n = int(self._st[K_.NLIVE])
        flat[np.asarray(self._live[:n], dtype=np.int64)] = np.asarray(self._lv[:n], dtype=np.float64)
        return flat.reshape(self._shape)

    @property
    def counts(self) -> np.ndarray:
        """Memorize's tallies as a dense (K, S, A, S) array: for tests and diagnostics only
        (it is K·S²·A·8 bytes; the bank itself holds only the successors seen)."""
        K, S, A = self._shape
        flat = np.zeros(K * S * A * S, dtype=np.int64)
        keys, vals = np.asarray(self._hk, dtype=np.int64), np.asarray(self._hv, dtype=np.int64)
        used = keys != K_.EMPTY
        flat[keys[used]] = vals[used]
        return flat.reshape(K, S, A, S)

    @property
    def model_size(self) -> int:
        """How many (slave, s, a, s') successors the model holds."""
        return int(self._st[K_.HSIZE])

    @property
    def live_traces(self) -> int:
        """How many traces the bank holds (0.0 ones included until the list fills up)."""
        return int(self._st[K_.NLIVE])

    def _ints(self, region: int) -> np.ndarray:
        at, K = int(self._st[region]), len(self.ks)  # where the region starts (the header holds it)
        return np.asarray(self._st[at : at + K], dtype=np.int64)

    @property
    def hits(self) -> np.ndarray:
        """t for every slave."""
        return self._ints(K_.HITS)

    @property
    def tries(self) -> np.ndarray:
        """T for every slave."""
        return self._ints(K_.TRIES)

    @property
    def confidence(self) -> np.ndarray:
        """conf_n = t / T for every slave (0 before its first prediction)."""
        return np.asarray(self._fs[self._conf : self._conf + len(self.ks)], dtype=np.float64)

    def predicted_states(self, n: int) -> np.ndarray:
        """ŝ_{n+k} = Predict(s_n, {a_{n-k}, ..., a_{n-1}}) per slave (line 22), or s_n where
        the slave does not predict yet (line 25); n is the step last observed."""
        if n != self._n:
            raise ValueError(f"predicted_states: the history holds step {self._n}, not {n}")
        return np.array([self._kernel.predict(self._ml, self._st, n, i) for i in range(len(self.ks))])


def warm_kernel(steps: int = 400) -> bool:
    """Load the compiled kernel's machine code now (numba loads each function's on its first
    call, about 0.2 s in all) by running a throwaway bank of one slave through `steps`
    steps of a fixed walk that fills its trace list and its counts table past their first
    sizes, so that a process's first Feedback is answered at full speed. False where the
    kernel runs interpreted (nothing to load)."""
    if load() is None:
        return False
    options = LearnerOptions(alpha=0.5, gamma=0.9, lam=0.9, policy=Policy("egreedy", 0.1))
    S, A = 97, 3  # more pairs than the first sizes hold: compact and rehash run too
    rng = generator(0, "warm-up")  # its draws reach nothing but this bank
    bank = DSarsaBank(S, A, [1], options, [rng], compiled=True)
    bank.observe(Feedback(0, 0, NO_ACTION, 0.0, 0))
    for n in range(1, steps):
        bank.observe(Feedback(0, n, n % A, -1.0, (n * 31) % S))
    bank.predicted_states(steps - 1)
    return True
