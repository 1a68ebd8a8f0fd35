"""A registered Gymnasium environment with Discrete spaces, as a dsarsa world.

The world spec is `gym:ID` or `gym:ID:KEY=VALUE,...`; each value is read as a JSON scalar
(true, false, null, a number or a "string"), and kept as a string when it is none of those
(`map_name=8x8`). Only ids already in Gymnasium's
registry are made: the `module:Env` form, which imports a module, is refused, since a
world spec may come from a Start message.

A Gymnasium env keeps its state inside, so this world is not a pure function as the
paper's worlds are. It is still a deterministic function of the seeds it is reset with
and the actions it is given: every episode starts with `reset(seed=...)`, the seed drawn
from the world's Generator, and so replaying a run's commands rebuilds it.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np

from dsarsa.common.config import MAX_REWARD
from dsarsa.common.errors import ConfigError, require

PREFIX = "gym:"
INSTALL = "pip install 'dsarsa[gym]' (bash deploy/bootstrap.sh installs it)"
_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_ID = re.compile(r"[A-Za-z0-9_./-]+")
_NUMBER = re.compile(r"-?(0|[1-9][0-9]{0,17})(\.[0-9]{1,17})?([eE][+-]?[0-9]{1,3})?")
_LITERALS = {"true": True, "false": False, "null": None}
MAX_SPEC = 1000


class WorldError(ConfigError):
    """The Gymnasium env failed while it ran (reset or step): one line, the env named."""


def _value(text: str, item: str):
    """A JSON scalar, or the text itself; Python's spellings of the literals are refused
    (the string 'False' is true)."""
    if text in _LITERALS:
        return _LITERALS[text]
    require(
        text.lower() not in ("true", "false", "null", "none"),
        f"keyword {item!r}: write true, false or null (JSON), not {text!r}, which would be a string",
    )
    if _NUMBER.fullmatch(text):
        return int(text) if text.lstrip("-").isdigit() else float(text)
    if len(text) >= 2 and text[0] == text[-1] == '"' and '"' not in text[1:-1] and "\\" not in text:
        return text[1:-1]
    return text


def parse_spec(spec: str) -> tuple[str, dict]:
    """(env id, keyword arguments) of `gym:ID[:KEY=VALUE,...]`; ConfigError names the fault."""
    require(spec.startswith(PREFIX), f"--world {spec[:80]!r} is not a gym:ID world")
    require(len(spec) <= MAX_SPEC, f"--world gym:... must be at most {MAX_SPEC} characters, got {len(spec)}")
    body = spec[len(PREFIX) :]
    env_id, _, rest = body.partition(":")
    require(
        bool(_ID.fullmatch(env_id)),
        f"--world gym:ID needs a registered Gymnasium id (letters, digits, _ . / -), got {env_id!r}",
    )
    kwargs: dict = {}
    if rest:
        for item in rest.split(","):
            key, eq, text = item.partition("=")
            require(
                bool(eq) and bool(_KEY.fullmatch(key)),
                f"--world {spec!r}: keyword {item!r} must be KEY=VALUE with KEY an identifier",
            )
            require(key not in kwargs, f"--world {spec!r}: keyword {key!r} given twice")
            require(key != "render_mode", f"--world {spec!r}: render_mode is not taken, a run does not render")
            kwargs[key] = _value(text, item)
    return env_id, kwargs


def _gymnasium():
    try:
        import gymnasium
    except ImportError:
        raise ConfigError(f"--world gym:... needs Gymnasium, which is not installed: {INSTALL}") from None
    return gymnasium


def make_gym_env(spec: str):
    """gymnasium.make of a spec, every failure a one-line ConfigError."""
    env_id, kwargs = parse_spec(spec)
    gym = _gymnasium()
    if env_id not in gym.registry:
        near = [i for i in sorted(gym.registry) if i.lower().split("-v")[0] == env_id.lower().split("-v")[0]]
        hint = f" (registered: {', '.join(near)})" if near else ""
        raise ConfigError(f"--world gym:{env_id}: no such registered Gymnasium env{hint}")
    try:
        return gym.make(env_id, **kwargs)
    except Exception as exc:  # the env's own constructor: a bad keyword or value
        text = str(exc).splitlines()[0] if str(exc) else ""
        raise ConfigError(f"--world {spec!r}: gymnasium.make failed: {type(exc).__name__}: {text}") from None


def declared_r_max(env) -> float | None:
    """An env's declared largest reward (`reward_range` of the unwrapped env), or None
    where it declares none or an infinite one."""
    rr: Any = getattr(getattr(env, "unwrapped", env), "reward_range", None)  # whatever the env declares
    try:
        top = float(rr[1])
    except (TypeError, ValueError, IndexError):
        return None
    return top if math.isfinite(top) else None


class GymWorld:
    """A Gymnasium env whose observation and action spaces are both Discrete.

    States are the observation minus the space's start (0..n-1), actions likewise. It has
    no "stay" action, so the delay line's `hold` prefill cannot be applied to it.
    """

    episodic = True

    def __init__(self, env, name: str):
        gym = _gymnasium()
        Discrete = gym.spaces.Discrete
        for what, space in (("observation", env.observation_space), ("action", env.action_space)):
            require(isinstance(space, Discrete), f"--world {name}: its {what} space must be Discrete, got {space}")
        self.env, self.name = env, name
        self.obs_start = int(env.observation_space.start)
        self.act_start = int(env.action_space.start)
        self.n_states = int(env.observation_space.n)
        self.n_actions = int(env.action_space.n)
        self.action_names = tuple(str(a + self.act_start) for a in range(self.n_actions))
        self.info: dict = {}  # the env's last info (ActionDelay passes it on)

    @property
    def r_max(self) -> float | None:
        return declared_r_max(self.env)

    def _state(self, obs) -> int:
        try:
            s = int(obs) - self.obs_start
        except (TypeError, ValueError):
            s = -1
        if not 0 <= s < self.n_states or obs != s + self.obs_start:
            raise WorldError(f"{self.name} returned observation {obs!r}, outside its space")
        return s

    def initial(self, rng: np.random.Generator) -> int:
        """Reset the env with a seed drawn from the world's Generator."""
        seed = int(rng.integers(2**63))
        try:
            obs, self.info = self.env.reset(seed=seed)
        except Exception as exc:
            raise self._failed("reset", exc) from None
        return self._state(obs)

    def _failed(self, what: str, exc: Exception) -> WorldError:
        text = str(exc).splitlines()[0] if str(exc) else ""
        return WorldError(f"{self.name}: env.{what} failed: {type(exc).__name__}: {text}"[:500])

    def step(self, state: int, action: int | None, rng: np.random.Generator) -> tuple[int, float, bool, bool]:
        """(next state, reward, terminated, truncated) of one env.step."""
        if action is None:
            raise WorldError(f"{self.name} has no stay action: the hold prefill cannot be applied")
        try:
            obs, reward, terminated, truncated, self.info = self.env.step(action + self.act_start)
            r = float(reward)
        except Exception as exc:
            raise self._failed("step", exc) from None
        if not (math.isfinite(r) and abs(r) <= MAX_REWARD):
            raise WorldError(f"{self.name} returned reward {reward!r}, not finite or beyond ±{MAX_REWARD:g}")
        return self._state(obs), r, bool(terminated), bool(truncated)

    def terminal(self, state: int) -> bool:
        """A reset never ends an episode in Gymnasium's API; only step() says terminated."""
        return False

    def close(self) -> None:
        self.env.close()
