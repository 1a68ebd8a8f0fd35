"""MBS+R-max (Walsh et al. 2007): R-max on the undelayed model, acting on a simulated state.

The model is learned from (s_{n-1}, a_{n-k-1}, s_n): the transition the k-delayed action
really caused. A pair is known after K1 visits; its first K1 outcomes are its model (R-max
freezes them). Unknown pairs are worth R_max at every step (the optimistic absorbing
state of R-max). Q comes from T steps of value iteration, redone when a pair becomes known
or a terminal state is first seen. The action is greedy (R-max explores by optimism) at
ŝ_{n+k}, the state reached by rolling the most likely model through the pending actions
a_{n-k}, ..., a_{n-1}.

On equal terms with dSARSA(λ)k: the model (counts, visits, rewards, ml, hits/tries)
learns only from n >= k+2, as Memorize does inside Algorithm 1's line 10 block (so, as
there, an episode's transition at n = k+1 is never learned), and before n = k+2 the
action is greedy at s_n itself (line 25). With early_predict it rolls out from step 0
through the actions sent so far, as dSARSA(λ)k's --early-predict does; what it learns is
the same either way. A terminal state is marked whenever it is seen (no action involved).

Only the history those read is kept (s_{n-1}, s_n and a_{n-k-1}, ..., a_{n-1}), so one
endless episode runs in bounded memory.
"""

from __future__ import annotations

import numpy as np

from dsarsa.common.errors import require
from dsarsa.common.messages import NO_ACTION, Feedback, Proposal
from dsarsa.slave.kernel import GREEDY, select


class MbsRmax:
    #: how often the history lists are cut back to what a step still reads.
    TRIM_EVERY = 64

    def __init__(
        self,
        n_states: int,
        n_actions: int,
        k: int,
        gamma: float,
        horizon: int,
        k1: int,
        r_max: float,
        rng: np.random.Generator,
        early_predict: bool = False,
        terminal_update: bool = True,
    ):
        require(k >= 0, f"--k must be >= 0, got {k}")
        require(horizon >= 1, f"--rmax-t must be >= 1, got {horizon}")
        require(k1 >= 1, f"--rmax-k1 must be >= 1, got {k1}")
        self.ks = [k]
        self.k, self.gamma, self.horizon, self.k1, self.r_max = k, gamma, horizon, k1, r_max
        self.early_predict = early_predict
        self.terminal_update = terminal_update  # learn at an episode's last step (as dSARSA(λ)k)
        S, A = n_states, n_actions
        self.counts = np.zeros((S, A, S), dtype=np.int64)
        self.visits = np.zeros((S, A), dtype=np.int64)
        self.reward_sum = np.zeros((S, A))
        self.terminal = np.zeros(S, dtype=bool)  # states seen with done: value 0
        # Unseen pairs predict s itself; ties go to the lowest state index (as in the bank).
        self.ml = np.broadcast_to(np.arange(S)[:, None], (S, A)).copy()
        self._ml = [s for s in range(S) for _ in range(A)]  # ml, flat, as Python ints: the rollouts' table
        self.Q = np.zeros((S, A))
        self._Q: list[float] = []  # Q, flat, as Python floats: what the action is chosen from
        self.hits = 0
        self.tries = 0
        self.rng = rng
        self._u: list[list[float]] = []  # the block of uniforms, two per decision (as the bank draws them)
        self._upos = 0
        self._scratch = [0.0] * A  # select's (softmax's) scratch
        self._A = A
        # The tails of the episode's history, each ending at the last step n observed.
        self._states: list[int] = []  # ..., s_{n-1}, s_n
        self._actions: list[int] = []  # ..., a_{n-2}, a_{n-1}
        self._n = -1  # the last step observed
        self._trim_at = self.TRIM_EVERY
        self.plans = 0
        self._plan()

    def _plan(self) -> None:
        """T-step value iteration on the known model, R-max values elsewhere."""
        known = self.visits >= self.k1
        total = np.maximum(self.visits, 1)[:, :, None]
        P = np.where(known[:, :, None], self.counts / total, 0.0)
        R = np.where(known, self.reward_sum / total[:, :, 0], 0.0)
        V = np.zeros(self.Q.shape[0])
        v_unknown = 0.0
        for _ in range(self.horizon):
            v_unknown = self.r_max + self.gamma * v_unknown
            Q = np.where(known, R + self.gamma * (P @ V), v_unknown)
            V = np.where(self.terminal, 0.0, Q.max(axis=1))
        self.Q = Q
        self._Q = Q.ravel().tolist()
        self.plans += 1

    def observe(self, fb: Feedback) -> list[Proposal]:
        n = fb.step
        if n == 0:
            self._states, self._actions = [fb.state], []
            self._n, self._trim_at = 0, self.TRIM_EVERY
            self.hits = self.tries = 0
        else:
            if n != self._n + 1 or fb.action == NO_ACTION:
                raise ValueError(f"feedback out of order: step {n}, expected {self._n + 1}")
            self._n = n
            self._actions.append(fb.action)
            self._states.append(fb.state)
            if n >= self._trim_at:
                del self._states[:-2]
                del self._actions[: -(self.k + 1)]
                self._trim_at = n + self.TRIM_EVERY
            replan = False
            learn = self.terminal_update or not fb.last
            if learn and fb.done and not self.terminal[fb.state]:  # s_n itself: no delayed action involved
                self.terminal[fb.state] = True
                replan = True
            # Our choice (Walsh et al. and the paper are silent): Algorithm 1's n >= k+2 warm-up.
            if learn and n >= self.k + 2:
                # a_{n-k-1} is the action that caused s_{n-1} -> s_n
                s, a, s_next = self._states[-2], self._actions[-self.k - 1], fb.state
                self.tries += 1
                A = self._A
                self.hits += int(self._ml[s * A + a] == s_next)
                if self.visits[s, a] < self.k1:
                    self.visits[s, a] += 1
                    self.counts[s, a, s_next] += 1
                    self.reward_sum[s, a] += fb.reward
                    row = self.counts[s, a]
                    self.ml[s, a] = self._ml[s * A + a] = int(row.argmax())
                    replan |= self.visits[s, a] == self.k1
            if replan:
                self._plan()
        if fb.last:
            return []
        s_hat = self._predict(n)
        if self._upos == len(self._u):  # 512 decisions' uniforms at a time, as the bank draws them
            self._u, self._upos = self.rng.random((512, 2)).tolist(), 0
        u0, u1 = self._u[self._upos]
        self._upos += 1
        A = self._A
        action = select(self._Q, s_hat * A, A, GREEDY, 0.0, u0, u1, self._scratch, 0)
        conf = self.hits / self.tries if self.tries else 0.0
        return [Proposal(fb.episode, n, self.k, action, conf)]

    def predicted_state(self, n: int) -> int:
        """The state the action is chosen at, n being the step last observed: ŝ_{n+k},
        rolled through the pending actions, from n = k+2 (with early_predict from step 0,
        through those sent so far); before that s_n itself."""
        if n != self._n:
            raise ValueError(f"predicted_state: the history holds step {self._n}, not {n}")
        return self._predict(n)

    def _predict(self, n: int) -> int:
        s, k = self._states[-1], self.k
        if k and (n >= k + 2 or self.early_predict):
            ml, A = self._ml, self._A
            for a in self._actions[-k:]:  # a_{max(0,n-k)}, ..., a_{n-1}
                s = ml[s * A + a]
        return s
