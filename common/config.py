"""One run's settings: a dataclass with a docstring per field, resolved to the paper's
section-5 meta-parameters wherever the user left a field unset."""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass, fields, replace
from typing import TypedDict

from dsarsa.common.errors import ConfigError, require

ALGOS = ("sarsa", "dsarsa", "dsarsa-k", "dsarsa-x", "dsarsa-r", "mbs-rmax")
KMAX_ALGOS = ("dsarsa-x", "dsarsa-r")
"""The algorithms bounded by --kmax rather than told --k."""


class Defaults(TypedDict):
    """A world family's meta-parameters, where a config leaves them unset."""

    alpha: float
    gamma: float
    lam: float
    policy: str
    dsarsa_policy: str
    rmax_k1: int
    kmax: int


# Section 5: (alpha, gamma, lambda, policy, policy for Schuitema's dSARSA(λ), K1, kmax).
_PAPER: dict[tuple[str, bool], Defaults] = {
    # 5.1.1: greedy, but softmax beta=0.1 for dSARSA(λ); MBS+R-max T=10, K1=1; kmax 15.
    ("maze", False): Defaults(
        alpha=1.0, gamma=0.5, lam=0.5, policy="greedy", dsarsa_policy="softmax:0.1", rmax_k1=1, kmax=15
    ),
    # 5.1.2: greedy for all; K1=10; kmax 5.
    ("maze", True): Defaults(
        alpha=0.1, gamma=0.5, lam=0.5, policy="greedy", dsarsa_policy="greedy", rmax_k1=10, kmax=5
    ),
    # 5.2.1: softmax beta=0.2 (the paper names no policy for dSARSA(λ): we use the same).
    ("cliff", False): Defaults(
        alpha=0.3, gamma=0.2, lam=0.4, policy="softmax:0.2", dsarsa_policy="softmax:0.2", rmax_k1=1, kmax=15
    ),
    # 5.2.2: softmax beta=0.5.
    ("cliff", True): Defaults(
        alpha=0.05, gamma=0.2, lam=0.4, policy="softmax:0.5", dsarsa_policy="softmax:0.5", rmax_k1=10, kmax=15
    ),
}


# Gymnasium worlds: the paper's values were tuned for its two worlds and do not carry over.
# These generic defaults (our choice) are the same for every gym:ID world and are named as
# defaults in the run's summary; the Gymnasium prefill is `random` (no env has a stay action).
GYM_DEFAULTS = Defaults(
    alpha=0.5, gamma=0.95, lam=0.5, policy="egreedy:0.05", dsarsa_policy="egreedy:0.05", rmax_k1=1, kmax=7
)
GYM_PREFIX = "gym:"

WORLD_NAMES = ("wmaze", "wmaze-noisy", "cliff", "cliff-noisy")
#: The paper's noise levels (section 5.1.2 and 5.2.2).
DEFAULT_SLIP = {"wmaze": 0.0, "wmaze-noisy": 0.3, "cliff": 0.0, "cliff-noisy": 0.1}


# -- the settings' value types ---------------------------------------------------------
MAX_ENTRIES = 1000
_NUMBER = re.compile(r"-?[0-9]{1,12}")  # ASCII digits only: str.isdigit() also takes '²'


@dataclass(frozen=True)
class DelaySchedule:
    """Delay k as a function of the run's global step: `5`, or `5@0,2@1500` (k=5 from step
    0, k=2 from global step 1500 on)."""

    entries: tuple[tuple[int, int], ...]  # (first global step, k), sorted, first at 0

    @classmethod
    def parse(cls, text: str | int) -> DelaySchedule:
        if isinstance(text, int):
            require(text >= 0, f"--delay must be >= 0, got {text}")
            return cls(((0, text),))
        text = str(text)
        shown = text if len(text) <= 80 else text[:77] + "..."
        parts = text.split(",")
        require(len(parts) <= MAX_ENTRIES, f"--delay takes at most {MAX_ENTRIES} entries, got {len(parts)}")
        entries = []
        for part in parts:
            k_text, _, at_text = part.strip().partition("@")
            if not (_NUMBER.fullmatch(k_text) and (not at_text or _NUMBER.fullmatch(at_text))):
                raise ConfigError(f"--delay must be K or K@STEP,K@STEP,..., got {shown!r}")
            k, at = int(k_text), int(at_text or 0)
            require(k >= 0, f"--delay must be >= 0, got {k}")
            require(at >= 0, f"--delay step must be >= 0, got {at} in {shown!r}")
            entries.append((at, k))
        steps = [at for at, _ in entries]
        require(steps == sorted(set(steps)), f"--delay steps must be strictly increasing, got {shown!r}")
        require(steps[0] == 0, f"--delay must start at step 0, got {shown!r}")
        return cls(tuple(entries))

    def at(self, global_step: int) -> int:
        if len(self.entries) == 1:
            return self.entries[0][1]
        k = self.entries[0][1]
        for first, kk in self.entries:
            if global_step >= first:
                k = kk
        return k

    @property
    def initial(self) -> int:
        return self.entries[0][1]

    @property
    def max_delay(self) -> int:
        return max(k for _, k in self.entries)

    def __str__(self) -> str:
        if len(self.entries) == 1:
            return str(self.entries[0][1])
        return ",".join(f"{k}@{at}" for at, k in self.entries)


MAX_RANDOM_DELAY = 1000
"""The largest delay a random --delay may draw."""


@dataclass(frozen=True)
class DelayDistribution:
    """A random delay, drawn for each command (beyond the paper, which has one constant
    delay): `LO-HI`, uniform over LO..HI, or `K:P,K:P,...`, delay K with probability P."""

    ks: tuple[int, ...]  # sorted, distinct
    ps: tuple[float, ...]  # their probabilities, summing to 1
    uniform: bool = False  # given as LO-HI

    @classmethod
    def parse(cls, text: str) -> DelayDistribution:
        shown = text if len(text) <= 80 else text[:77] + "..."
        lo, dash, hi = text.partition("-")
        if dash:
            if not (_NUMBER.fullmatch(lo) and _NUMBER.fullmatch(hi)) or not 0 <= int(lo) < int(hi):
                raise ConfigError(f"--delay LO-HI needs whole numbers 0 <= LO < HI, got {shown!r}")
            require(int(hi) <= MAX_RANDOM_DELAY, f"--delay LO-HI must have HI <= {MAX_RANDOM_DELAY}, got {shown!r}")
            ks = tuple(range(int(lo), int(hi) + 1))
            return cls(ks, tuple(1.0 / len(ks) for _ in ks), uniform=True)
        parts = text.split(",")
        require(len(parts) <= MAX_ENTRIES, f"--delay takes at most {MAX_ENTRIES} entries, got {len(parts)}")
        pairs: list[tuple[int, float]] = []
        for part in parts:
            k_text, colon, p_text = part.strip().partition(":")
            try:
                p = float(p_text)
            except ValueError:
                p = -1.0
            if not (colon and _NUMBER.fullmatch(k_text) and math.isfinite(p) and 0 < p <= 1):
                raise ConfigError(f"--delay K:P,K:P,... needs whole K >= 0 and 0 < P <= 1, got {shown!r}")
            k = int(k_text)
            require(0 <= k <= MAX_RANDOM_DELAY, f"--delay K:P must have 0 <= K <= {MAX_RANDOM_DELAY}, got {shown!r}")
            pairs.append((k, p))
        named = [k for k, _ in pairs]
        require(len(set(named)) == len(named), f"--delay K:P names each K once, got {shown!r}")
        total = sum(p for _, p in pairs)
        require(abs(total - 1.0) <= 1e-9, f"--delay K:P probabilities must sum to 1, got {total:g} in {shown!r}")
        pairs.sort()
        return cls(tuple(k for k, _ in pairs), tuple(p for _, p in pairs))

    @property
    def initial(self) -> int:
        """The delay a known-delay learner is told by default: the most likely (the
        smallest of equals)."""
        best = max(self.ps)
        return next(k for k, p in zip(self.ks, self.ps) if p == best)

    @property
    def max_delay(self) -> int:
        return self.ks[-1]

    def draw(self, rng) -> int:
        """One command's delay, from `rng` (the delay line's Generator)."""
        if self.uniform:
            return self.ks[0] + int(rng.integers(len(self.ks)))
        return self.ks[int(rng.choice(len(self.ks), p=self.ps))]

    def __str__(self) -> str:
        if self.uniform:
            return f"{self.ks[0]}-{self.ks[-1]}"
        return ",".join(f"{k}:{p:g}" for k, p in zip(self.ks, self.ps))


def parse_delay(text: str | int) -> DelaySchedule | DelayDistribution:
    """--delay: a constant K, a schedule K@STEP,..., or a random LO-HI or K:P,..."""
    if isinstance(text, str) and ("-" in text.lstrip("-") or ":" in text):
        return DelayDistribution.parse(text)
    return DelaySchedule.parse(text)


def parse_prefill(text: str | int, n_actions: int | None = None) -> str | int:
    """`hold`, `random`, or an action index."""
    if isinstance(text, int) or _NUMBER.fullmatch(str(text)):
        index = int(text)
        limit = f" < {n_actions}" if n_actions is not None else ""
        require(
            index >= 0 and (n_actions is None or index < n_actions),
            f"--prefill action index must be >= 0{limit}, got {index}",
        )
        return index
    require(text in ("hold", "random"), f"--prefill must be hold, random or an action index, got {str(text)[:40]!r}")
    return str(text)


def parse_policy(text: str) -> tuple[str, float]:
    """(kind, parameter) of `greedy`, `softmax:BETA` or `egreedy:EPS`."""
    kind, _, value = str(text).partition(":")
    if kind == "greedy" and not value:
        return "greedy", 0.0
    if kind in ("softmax", "egreedy") and value:
        try:
            param = float(value)
        except ValueError:
            raise ConfigError(f"--policy {kind}: parameter must be a number, got {value!r}") from None
        if kind == "softmax":
            require(param >= 0 and math.isfinite(param), f"--policy softmax:BETA needs BETA >= 0, got {param}")
        else:
            require(0 <= param <= 1, f"--policy egreedy:EPS needs 0 <= EPS <= 1, got {param}")
        return kind, param
    raise ConfigError(f"--policy must be greedy, softmax:BETA or egreedy:EPS, got {text!r}")


def policy_name(kind: str, param: float) -> str:
    return kind if kind == "greedy" else f"{kind}:{param:g}"


@dataclass(frozen=True)
class RunConfig:
    """Everything that decides a run. `None` means "the paper's value for this world"."""

    world: str = "wmaze"
    """wmaze, wmaze-noisy, cliff, cliff-noisy, maze:PATH, or gym:ID[:KEY=VALUE,...]."""
    slip: float | None = None
    """Probability that an action is replaced by a random other one (0.3 noisy maze, 0.1 noisy cliff)."""
    h: int = 10
    """Number of cliff states s_1..s_h (our reconstruction; the paper does not give it)."""
    delay: str = "5"
    """True control delay k of the env's delay line: K, or a schedule K@STEP,K@STEP."""
    prefill: str | int | None = None
    """What the world applies before the first command arrives: hold, random or an action
    index (default hold; random on gym:ID worlds, which have no stay action)."""
    algo: str = "dsarsa-x"
    """sarsa, dsarsa (Schuitema), dsarsa-k, dsarsa-x, dsarsa-r (random delays) or mbs-rmax."""
    k: int | None = None
    """The delay a known-delay learner is told (dsarsa, dsarsa-k, mbs-rmax); default: the initial --delay."""
    kmax: int | None = None
    """dsarsa-x's bound: slaves k = 0..kmax (paper: 15, or 5 on the noisy maze); dsarsa-r's
    bound on a command's delay."""
    ack: bool = False
    """Each Observation carries the step of the command applied to produce it (none for
    the prefill), as a plant echoes a sequence number; off, nothing of the delay crosses
    the link."""
    alpha: float | None = None
    """Learning rate α."""
    gamma: float | None = None
    """Discount factor γ."""
    lam: float | None = None
    """Trace-decay parameter λ."""
    policy: str | None = None
    """greedy, softmax:BETA or egreedy:EPS."""
    confidence_scope: str = "episode"
    """Reset a slave's t and T each episode (the paper) or keep them for the whole run."""
    confidence_window: int = 0
    """If > 0: confidence over the last W predictions only (a forgetting variant; not the paper's)."""
    early_predict: bool = False
    """Predict from step 0 instead of acting on Q(s_n) until n >= k+2 (needs the hold prefill)."""
    terminal_update: bool = True
    """Learn an episode's last transitions when it terminates (Algorithm 1 as written does not)."""
    rmax_t: int = 10
    """MBS+R-max: planning horizon T of value iteration."""
    rmax_k1: int | None = None
    """MBS+R-max: visits after which a pair is known (paper: 1 noiseless, 10 noisy)."""
    rmax_r: float | None = None
    """MBS+R-max: the optimistic reward R_max (default: the world's; a gym env's reward_range)."""
    episodes: int | None = None
    """Episodes per run (the maze's default: 100). Exclusive with --steps."""
    max_steps: int | None = None
    """Truncate an episode after this many steps (default 10000 in episodic worlds)."""
    steps: int | None = None
    """Steps per run in all, episodes restarting on termination (the cliff's default: 3000)."""
    runs: int = 10
    """Independent runs; run r uses seed + r."""
    seed: int = 0
    """Root seed."""

    @property
    def family(self) -> str:
        if self.world.startswith(GYM_PREFIX):
            return "gym"
        return "cliff" if self.world.startswith("cliff") else "maze"

    def defaulted(self) -> list[str]:
        """The settings an unresolved config leaves to resolve()'s defaults (those that
        apply to its algorithm): meta-parameters, kmax, the budget."""
        mbs = self.algo == "mbs-rmax"
        names = [
            n for n in ("alpha", "gamma", "lam", "policy") if getattr(self, n) is None and not (mbs and n != "gamma")
        ]
        if self.algo in KMAX_ALGOS and self.kmax is None:
            names.append("kmax")
        if self.episodes is None and self.steps is None:
            names.append("budget")
        return names

    def resolve(self) -> RunConfig:
        """Fill every unset field from the paper and check every rule."""
        require(self.algo in ALGOS, f"--algo must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        slip = self.slip if self.slip is not None else DEFAULT_SLIP.get(self.world, 0.0)
        require(0.0 <= slip <= 1.0, f"--slip must be in [0, 1], got {slip}")
        gym = self.family == "gym"
        paper = GYM_DEFAULTS if gym else _PAPER[(self.family, slip > 0)]
        schedule = parse_delay(self.delay)
        prefill = parse_prefill(("random" if gym else "hold") if self.prefill is None else self.prefill)
        require(
            not (gym and prefill == "hold"),
            f"--prefill hold needs a stay action, and a Gymnasium env has none: use random "
            f"(the default on {self.world}) or an action index",
        )
        require(
            self.rmax_r is None or (math.isfinite(self.rmax_r) and abs(self.rmax_r) <= MAX_REWARD),
            f"--rmax-r must be a finite number within ±{MAX_REWARD:g} (the bound on a reward), got {self.rmax_r}",
        )
        require(
            self.rmax_r is None or self.algo == "mbs-rmax",
            f"--rmax-r applies only to --algo mbs-rmax, got {self.rmax_r}",
        )
        require(self.runs >= 1, f"--runs must be >= 1, got {self.runs}")
        require(
            0 <= self.seed <= MAX_SEED - self.runs,
            f"--seed must be in [0, 2**63 - 1 - runs] (run seeds cross the wire as 64-bit ints), got {self.seed}",
        )
        require(self.h >= 2, f"--h must be >= 2, got {self.h}")
        require(self.rmax_t >= 1, f"--rmax-t must be >= 1, got {self.rmax_t}")
        require(self.rmax_t <= MAX_RMAX_T, f"--rmax-t must be <= {MAX_RMAX_T}, got {self.rmax_t}")
        require(
            not (self.episodes is not None and self.steps is not None), "--episodes and --steps are exclusive, got both"
        )
        episodic = self.family != "cliff"
        episodes, steps = self.episodes, self.steps
        if episodes is None and steps is None:
            episodes, steps = (100, None) if episodic else (None, 3000)
        require(episodes is None or episodes >= 1, f"--episodes must be >= 1, got {episodes}")
        require(steps is None or steps >= 1, f"--steps must be >= 1, got {steps}")
        max_steps = self.max_steps if self.max_steps is not None else (10_000 if episodic else None)
        require(max_steps is None or max_steps >= 1, f"--max-steps must be >= 1, got {max_steps}")
        require(
            episodic or steps is not None or max_steps is not None,
            f"--episodes on {self.world} needs --max-steps (the cliff never terminates), got --episodes {episodes}",
        )

        if self.algo == "sarsa":
            require(self.k in (None, 0), f"--k does not apply to --algo sarsa (k = 0), got {self.k}")
            k = 0
        elif self.algo in KMAX_ALGOS:
            require(self.k is None, f"--k does not apply to --algo {self.algo} (use --kmax)")
            k = None
        else:
            k = schedule.initial if self.k is None else self.k
            require(k >= 0, f"--k must be >= 0, got {k}")
        if self.algo in KMAX_ALGOS:
            kmax = paper["kmax"] if self.kmax is None else self.kmax
            require(kmax >= 0, f"--kmax must be >= 0, got {kmax}")
            require(kmax <= MAX_KMAX, f"--kmax must be <= {MAX_KMAX}, got {kmax}")
        else:
            require(self.kmax is None, f"--kmax applies only to --algo dsarsa-x or dsarsa-r, got {self.kmax}")
            kmax = None
        mbs = self.algo == "mbs-rmax"
        if mbs:
            # R-max explores by optimism and plans its values: it acts greedily, with no step
            # size and no trace, so these settings would be recorded but never used.
            for name in ("alpha", "lam"):
                value = getattr(self, name)
                require(
                    value is None,
                    f"--{name} does not apply to --algo mbs-rmax (it plans by value iteration), got {value}",
                )
            require(
                self.policy in (None, "greedy"),
                "--policy does not apply to --algo mbs-rmax "
                f"(R-max acts greedily on its planned values), got {self.policy!r}",
            )
            require(
                self.confidence_scope == "episode" and self.confidence_window == 0,
                "--confidence-scope and --confidence-window do not apply to --algo mbs-rmax "
                "(a single learner: no master chooses by confidence)",
            )
        policy = self.policy or (paper["dsarsa_policy"] if self.algo == "dsarsa" else paper["policy"])
        policy = "greedy" if mbs else policy_name(*parse_policy(policy))
        rmax_k1 = paper["rmax_k1"] if self.rmax_k1 is None else self.rmax_k1
        require(rmax_k1 >= 1, f"--rmax-k1 must be >= 1, got {rmax_k1}")
        # The early rollout treats the steps before the first command as holds.
        require(not self.early_predict or prefill == "hold", f"--early-predict needs --prefill hold, got {prefill!r}")
        require(
            self.confidence_scope in ("episode", "run"),
            f"--confidence-scope must be episode or run, got {self.confidence_scope!r}",
        )
        require(self.confidence_window >= 0, f"--confidence-window must be >= 0, got {self.confidence_window}")
        require(
            self.confidence_window <= MAX_WINDOW,
            f"--confidence-window must be <= {MAX_WINDOW}, got {self.confidence_window}",
        )
        out = replace(
            self,
            slip=slip,
            delay=str(schedule),
            prefill=prefill,
            k=k,
            kmax=kmax,
            policy=policy,
            alpha=None if mbs else paper["alpha"] if self.alpha is None else self.alpha,
            gamma=paper["gamma"] if self.gamma is None else self.gamma,
            lam=None if mbs else paper["lam"] if self.lam is None else self.lam,
            rmax_k1=rmax_k1,
            episodes=episodes,
            steps=steps,
            max_steps=max_steps,
        )
        require(mbs or (out.alpha is not None and 0 < out.alpha <= 1), f"--alpha must be in (0, 1], got {out.alpha}")
        require(out.gamma is not None and 0 <= out.gamma <= 1, f"--gamma must be in [0, 1], got {out.gamma}")
        require(mbs or (out.lam is not None and 0 <= out.lam <= 1), f"--lam must be in [0, 1], got {out.lam}")
        return out

    @property
    def n_slaves(self) -> int:
        if self.algo != "dsarsa-x":
            return 1
        assert self.kmax is not None, "resolve() sets kmax for dsarsa-x"
        return self.kmax + 1

    @property
    def slave_ks(self) -> list[int]:
        """The delays the slaves assume: 0..kmax for dsarsa-x, else the one k (dsarsa-r's
        one slave is named by its bound kmax)."""
        if self.algo in KMAX_ALGOS:
            assert self.kmax is not None, "resolve() sets kmax for dsarsa-x and dsarsa-r"
            return list(range(self.kmax + 1)) if self.algo == "dsarsa-x" else [self.kmax]
        assert self.k is not None, "resolve() sets k for every algorithm but dsarsa-x and dsarsa-r"
        return [self.k]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RunConfig:
        """A config from a results file or a Start message: names and value types are
        checked here, every other rule by resolve()."""
        names = {f.name: str(f.type) for f in fields(cls)}  # strings: annotations are postponed
        unknown = sorted(set(d) - set(names))
        require(not unknown, f"unknown config keys {unknown}")
        for name, value in d.items():
            allowed = _ALLOWED[names[name]]
            require(
                type(value) in allowed or (float in allowed and type(value) is int),
                f"config {name} must be {names[name]}, got {type(value).__name__}",
            )
        return cls(**d)


#: Value types a config field of each annotation takes (an int is also a float).
_ALLOWED: dict[str, set[type]] = {
    "str": {str},
    "str | int": {str, int},
    "str | int | None": {str, int, type(None)},
    "int": {int},
    "int | None": {int, type(None)},
    "float | None": {float, type(None)},
    "bool": {bool},
    "str | None": {str, type(None)},
}

#: Bounds that keep a config from the wire from asking for unbounded work.
MAX_REWARD = 1e9
"""The largest reward magnitude anywhere: the wire refuses a larger one (a forged stream of
1e308 would make Q inf, then nan), a world that returns one fails, and --rmax-r is
bounded by it."""
MAX_SEED = 2**63 - 1
MAX_KMAX = 1024
MAX_RMAX_T = 10_000
MAX_WINDOW = 1_000_000

#: The most a run's learners may allocate up front, in bytes, as build_world counts it: per
#: slave Q, the traces and ml, S x A entries of 8 bytes each (MBS+R-max: also its dense
#: S x A x S planning arrays). Memorize's counts are sparse and grow with the transitions
#: seen, so they are not counted. Resident memory runs some 2-3 times the count (Python's
#: list mirror of ml, the live-trace map, the counts as they grow; 64 MiB counted was
#: kmax 15 on 43,000 cells, 193 MB peak RSS over 3,000 steps), so 1 GiB counted stays
#: within a few GiB: kmax 15 on some 700,000 cells, or MBS+R-max on some 3,300 states x 4.
MODEL_LIMIT = 1 << 30
