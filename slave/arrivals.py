"""What a learner can know of a random, ordered control delay from the acknowledged commands.

The link is the delay line's (envsvc/delayline.py): command i, sent at step i, arrives at
A_i = max(i + d_i, A_{i-1}) with d_i drawn independently from one distribution p over
0..kmax; each step applies the newest arrived command c_j = max{i : A_i <= j} and holds it.
An acknowledgement tells the learner c_j for each step j, nothing more.

Two consequences shape this module.

* The arrival process is a Markov chain in c_j. Given c_{j-1} = c, command c+1 has not
  arrived by step j-1, so it arrives at step j with the hazard p(x) / P(d >= x) of its
  age x = j - (c+1); each later command c+i, not yet conditioned on anything (command c+1
  blocks it), arrives with it with probability P(d <= j - (c+i)). `arrival_outcomes`
  rolls this chain forward exactly.
* What the acks say about p is censored. The first pending command (c+1) is watched from
  the step it becomes first, so its arrival age is exact. A command that arrives in the
  same step as its predecessor was never watched: only d_i <= its age is known. The
  chain's likelihood factorises over the commands into p(x_i) for each watched one (the
  factor P(d >= age) of becoming first pending cancels against its hazards, so no
  truncation correction is due) and P(d <= age_i) for each of the others. `DelayEstimate`
  is the nonparametric maximum-likelihood estimate of p from such intervals, by Turnbull's
  EM ("The empirical distribution function with arbitrarily grouped, censored and
  truncated data", JRSS B 38, 1976).
"""

from __future__ import annotations

import numpy as np

from dsarsa.common.errors import require

#: New observations after which the estimate is refitted (a cached fit is used between).
REFIT_EVERY = 32
#: EM stops when no probability moves by more than this, or after MAX_EM iterations.
EM_TOL, MAX_EM = 1e-10, 200


class DelayEstimate:
    """The NPMLE of the delay distribution over 0..kmax from intervals: delays known to
    lie in [lo, hi].

    Before any observation the estimate is uniform over 0..kmax (a choice: the bound is
    all the learner is told). The fit starts each time from uniform, so it is a function
    of the counts alone."""

    __slots__ = ("kmax", "floor", "counts", "seen", "_fit", "_fit_at", "_tables")

    def __init__(self, kmax: int, floor: float = 0.0):
        """`floor`: the share of the uniform distribution mixed into the fit, so that no
        delay in 0..kmax is ever ruled out (for estimates from inferred arrivals)."""
        require(kmax >= 0, f"--kmax must be >= 0, got {kmax}")
        require(0.0 <= floor <= 1.0, f"floor must be in [0, 1], got {floor}")
        self.kmax, self.floor = kmax, floor
        n = kmax + 1
        self.counts = np.zeros((n, n))  # [lo, hi]
        self.seen = 0
        self._fit = np.full(n, 1.0 / n)
        self._fit_at = 0
        self._tables = Tables(self._fit)

    def add(self, lo: int, hi: int) -> None:
        """One delay in [lo, hi] (clipped to 0..kmax)."""
        hi = min(max(hi, 0), self.kmax)
        self.counts[min(max(lo, 0), hi), hi] += 1
        self.seen += 1

    def pmf(self) -> np.ndarray:
        """p(0..kmax), refitted when REFIT_EVERY observations have come since the last fit."""
        if self.seen and (self._fit_at == 0 or self.seen - self._fit_at >= REFIT_EVERY):
            self._fit = (1.0 - self.floor) * self.fit() + self.floor / (self.kmax + 1)
            self._fit_at = self.seen
            self._tables = Tables(self._fit)
        return self._fit

    def tables(self) -> Tables:
        """The arrival chain's tables of pmf()."""
        self.pmf()
        return self._tables

    def fit(self) -> np.ndarray:
        """Turnbull's EM: each interval spreads its weight over [lo, hi] in proportion to p."""
        n = self.kmax + 1
        idx = np.argwhere(self.counts > 0)
        w = self.counts[tuple(idx.T)]
        d = np.arange(n)
        inside = (d[None, :] >= idx[:, :1]) & (d[None, :] <= idx[:, 1:])  # [interval, d]
        p = np.full(n, 1.0 / n)
        for _ in range(MAX_EM):
            new = ((w / (inside @ p))[:, None] * inside * p[None, :]).sum(axis=0)
            new /= new.sum()
            done = np.abs(new - p).max() <= EM_TOL
            p = new
            if done:
                break
        return p


class AckTracker:
    """Turns the acknowledged command of each step into DelayEstimate observations.

    `step(j, c)` is told c_j, the newest command applied at step j (-1: none yet, the
    prefill); the first pending command c_j + 1 is watched from then on."""

    __slots__ = ("estimate", "newest")

    def __init__(self, estimate: DelayEstimate):
        self.estimate = estimate
        self.newest = -1

    def reset(self) -> None:
        """A new episode: nothing sent yet (commands still in flight at the end are not
        counted, a choice: they are censored on the right)."""
        self.newest = -1

    def step(self, j: int, c: int) -> None:
        if c <= self.newest:
            if c == self.newest:
                # still pending: the first pending command's age grows; nothing to record
                return
            raise ValueError(f"acknowledged command {c} at step {j} is older than {self.newest}")
        first = self.newest + 1
        est = self.estimate
        est.add(j - first, j - first)  # watched: its arrival age is exact
        for i in range(first + 1, c + 1):  # arrived with it: only d_i <= its age is known
            est.add(0, j - i)
        self.newest = c


class Tables:
    """The arrival chain's numbers for one estimate p, as Python floats: the hazard and
    the CDF of each age, and the hold distribution after each arrival age."""

    __slots__ = ("kmax", "hazard", "cdf", "holds", "_moves")

    def __init__(self, p: np.ndarray):
        kmax = self.kmax = len(p) - 1
        pl = [float(x) for x in p]
        G = [sum(pl[x:]) for x in range(kmax + 2)]  # G[x] = P(d >= x)
        #: P(arrives at age x | not before), x = 0..kmax (certain past kmax).
        self.hazard = [pl[x] / G[x] if G[x] > 0.0 else 1.0 for x in range(kmax + 1)]
        #: P(d <= x), x = 0..kmax.
        self.cdf = [min(1.0, sum(pl[: x + 1])) for x in range(kmax + 1)]
        #: holds[lo]: (h, P(h)) for command t held h steps when it arrived lo steps after
        #: it was sent and command t+1 had not: d_{t+1} >= lo, h = 1 + d_{t+1} - lo.
        self.holds: list[list[tuple[int, float]]] = []
        for lo in range(kmax + 2):
            tail = G[lo]
            if tail <= 0.0:  # a choice where the estimate gives no room: held one step
                self.holds.append([(1, 1.0)])
            else:
                self.holds.append([(1 + d - lo, pl[d] / tail) for d in range(lo, kmax + 1) if pl[d] > 0.0])
        #: step()'s moves by (j - c, last - c), which is all they depend on, relative to c.
        self._moves: dict[tuple[int, int], tuple[list[tuple[int, float]], float]] = {}

    def arrives(self, age: int) -> float:
        """The hazard of the first pending command at `age`."""
        return 0.0 if age < 0 else (1.0 if age > self.kmax else self.hazard[age])

    def arrived(self, age: int) -> float:
        """P(d <= age) of a command no other blocks."""
        return 0.0 if age < 0 else (1.0 if age >= self.kmax else self.cdf[age])

    def step(self, j: int, c: int, last: int) -> tuple[list[tuple[int, float]], float]:
        """One step of the chain: P(c_j = c') for c' = c..last given c_{j-1} = c, and the
        probability that command last+1 has arrived too. Command c+1 arrives with its
        hazard; each later one, with it, with P(d <= its age)."""
        q = self.arrives(j - (c + 1))  # c+1 .. i have arrived
        out = [(c, 1.0 - q)] if q < 1.0 else []
        i = c + 1
        while q > 0.0 and i <= last:
            f = self.arrived(j - (i + 1))
            if f < 1.0:
                out.append((i, q * (1.0 - f)))  # i is the newest arrived
            q *= f
            i += 1
        return out, q

    def moves(self, age: int, span: int) -> tuple[list[tuple[int, float]], float]:
        """step(j, c, c + span) with j = c + age, its commands given as offsets from c
        (computed once per estimate: the chain asks for the same few again and again)."""
        got = self._moves.get((age, span))
        if got is None:
            got = self._moves[(age, span)] = self.step(age, 0, span)
        return got


def arrival_outcomes(
    tables: Tables, t: int, newest: int, s: int, act, roll
) -> tuple[list[tuple[float, int, int]], float]:
    """Where and when command t takes effect, exactly, for the chain of the module's
    docstring.

    `newest` is c_{t-1} (-1: none yet), `s` the state at step t, `act(i)` the action of
    command i < t and `roll(x, a)` the model's successor of x under a (a None: the
    prefill, which the model takes as no move, a choice). Returns the outcomes
    (probability, arrival step A_t, predicted state at A_t) in which command t is applied,
    and the probability that it is overtaken on arrival (never applied)."""
    moves_of = tables.moves
    states: dict[tuple[int, int], float] = {(newest, s): 1.0}
    out: dict[tuple[int, int], float] = {}
    after: dict[tuple[int, int], int] = {}  # (c, x) -> roll(x, act(c)): the model does not change here
    overtaken = 0.0
    j = t
    while states:
        nxt: dict[tuple[int, int], float] = {}
        chain: dict[int, tuple[list[tuple[int, float]], float]] = {}  # c -> this step's moves
        for (c, x), pr in sorted(states.items()):  # sorted: the sums run in one order
            got = chain.get(c)
            if got is None:
                got = chain[c] = moves_of(j - c, t - c)
            moves, beyond = got
            overtaken += pr * beyond  # command t+1 arrived too: t is overtaken
            for off, w in moves:
                c2 = c + off
                if c2 == t:
                    key = (j, x)
                    out[key] = out.get(key, 0.0) + pr * w
                else:  # the newest arrived (or still the held one) applies at step j
                    key = (c2, x)
                    y = after.get(key)
                    if y is None:
                        y = after[key] = roll(x, act(c2) if c2 >= 0 else None)
                    key = (c2, y)
                    nxt[key] = nxt.get(key, 0.0) + pr * w
        states = nxt
        j += 1
        require(j <= t + tables.kmax + 2, "arrival_outcomes: command t arrives within kmax steps")
    return [(w, j, x) for (j, x), w in sorted(out.items())], overtaken
