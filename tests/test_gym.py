"""Gymnasium worlds (`--world gym:ID`), the ActionDelay wrapper and the agents' API."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from dsarsa.common.config import RunConfig  # noqa: E402
from dsarsa.common.errors import ConfigError  # noqa: E402
from dsarsa.common.messages import Command  # noqa: E402
from dsarsa.deploy.agents import make_agent  # noqa: E402
from dsarsa.deploy.cli import main  # noqa: E402
from dsarsa.deploy.compose import run_once  # noqa: E402
from dsarsa.envsvc.build import build_env, make_world  # noqa: E402
from dsarsa.envsvc.gymworld import parse_spec  # noqa: E402
from dsarsa.envsvc.wrappers import ActionDelay  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CLIFF = "gym:CliffWalking-v1"
LAKE = "gym:FrozenLake-v1:map_name=8x8,is_slippery=false"


def cli(args, capsys):
    rc = main(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


def run_json(tmp_path, capsys, *flags):
    out = tmp_path / "r.json"
    rc, text, err = cli(["run", *flags, "--jobs", "1", "--out", str(out)], capsys)
    assert rc == 0, err
    return json.loads(out.read_text()), text


# -- end to end --------------------------------------------------------------------------


@pytest.mark.parametrize(
    "world, delay, kmax, episodes", [(CLIFF, 3, 6, 40), ("gym:Taxi-v4", 2, 4, 40), (LAKE, 4, 6, 60)]
)
def test_dsarsa_x_finds_the_true_delay_of_a_gym_world(world, delay, kmax, episodes, tmp_path, capsys):
    data, text = run_json(
        tmp_path,
        capsys,
        "--world",
        world,
        "--delay",
        str(delay),
        "--algo",
        "dsarsa-x",
        "--kmax",
        str(kmax),
        "--episodes",
        str(episodes),
        "--runs",
        "2",
    )
    for run in data["runs"]:
        chosen = np.asarray(run["predicted_delay"][200:])
        assert chosen.size > 500 and np.mean(chosen == delay) > 0.8, np.bincount(chosen)
    assert f"most chosen k = {delay}" in text
    assert "generic defaults for Gymnasium worlds" in text and "prefill random" in text
    assert data["config"]["prefill"] == "random"


def test_a_gym_run_is_reproducible_and_the_seed_matters(tmp_path, capsys):
    flags = ("--world", CLIFF, "--delay", "2", "--algo", "dsarsa-k", "--episodes", "5", "--runs", "1")
    a, _ = run_json(tmp_path, capsys, *flags, "--seed", "3")
    b, _ = run_json(tmp_path, capsys, *flags, "--seed", "3")
    c, _ = run_json(tmp_path, capsys, *flags, "--seed", "4")
    assert a["runs"] == b["runs"]
    assert a["runs"][0]["episode_lengths"] != c["runs"][0]["episode_lengths"]


def test_a_time_limit_truncates_and_a_goal_terminates():
    """TimeLimit's truncated reaches the learners as truncated, not done (as --max-steps)."""
    cfg = RunConfig(
        world="gym:FrozenLake-v1:max_episode_steps=4", delay="1", algo="dsarsa-k", episodes=30, runs=1
    ).resolve()
    lengths = run_once(cfg, 0).record.episode_lengths
    assert max(lengths) <= 4 and lengths.count(4) >= 1
    env = build_env(cfg, 0)
    env.reset(0)
    for step in range(4):
        obs = env.step(Command(0, step, 0))  # LEFT at the edge: stays, never ends
    assert (obs.done, obs.truncated) == (False, True)
    env = build_env(RunConfig(world="gym:FrozenLake-v1:is_slippery=false", delay="0", algo="sarsa").resolve(), 0)
    env.reset(0)
    for step, a in enumerate([1, 1, 2, 1, 2, 2]):  # D, D, R, D, R, R: to the goal
        obs = env.step(Command(0, step, a))
    assert (obs.done, obs.truncated, obs.reward) == (True, False, 1.0)


@pytest.mark.parametrize("terminated", [True, False])
def test_only_a_terminated_episode_learns_its_last_transition(terminated):
    """δ = r_2 - Q(s_1, a_1) bootstraps from zero on termination only (the trace carries
    γλ of it back to (s_0, a_0)); a truncated episode's last reward is not learned as if
    the world had ended there."""
    agent = make_agent("sarsa", n_states=3, n_actions=1, alpha=0.5, gamma=0.95, lam=0.5, policy="greedy")
    assert agent.act(0) == 0 and agent.act(1, 0.0) == 0
    assert agent.act(2, 1.0, terminated, not terminated) is None
    q = agent.learner.Q[0, :, 0].tolist()
    assert q == ([0.5 * 0.95 * 0.5, 0.5, 0.0] if terminated else [0.0, 0.0, 0.0])


# -- bad input ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--world", "gym:CartPole-v1"], "observation space must be Discrete"),
        (["--world", "gym:NoSuchEnv-v0"], "no such registered Gymnasium env"),
        (["--world", "gym:FrozenLake-v2"], "registered: FrozenLake-v1"),
        (["--world", "gym:FrozenLake-v1:no_such=1"], "gymnasium.make failed: TypeError"),
        (["--world", "gym:FrozenLake-v1:map_name=9x9"], "gymnasium.make failed"),
        (["--world", "gym:FrozenLake-v1:=1"], "must be KEY=VALUE with KEY an identifier"),
        (["--world", "gym:FrozenLake-v1:map name=8x8"], "must be KEY=VALUE with KEY an identifier"),
        (["--world", "gym:FrozenLake-v1:is_slippery"], "must be KEY=VALUE"),
        (["--world", "gym:FrozenLake-v1:a=1,a=2"], "given twice"),
        (["--world", "gym:gymnasium.envs:Foo-v0"], "must be KEY=VALUE"),
        (["--world", "gym:"], "needs a registered Gymnasium id"),
        (["--world", "gym:" + "x" * 2000], "at most 1000 characters"),
        (["--world", CLIFF, "--prefill", "hold"], "--prefill hold needs a stay action"),
        (["--world", CLIFF, "--prefill", "4"], "--prefill action index must be >= 0 < 4, got 4"),
        (["--world", CLIFF, "--algo", "mbs-rmax"], "declares no reward range: give --rmax-r R"),
        (["--world", CLIFF, "--rmax-r", "1"], "--rmax-r applies only to --algo mbs-rmax"),
        (["--world", CLIFF, "--algo", "mbs-rmax", "--rmax-r", "inf"], "--rmax-r must be a finite number"),
        (["--world", CLIFF, "--early-predict"], "--early-predict needs --prefill hold"),
        (["--world", "gym:FrozenLake-v1:is_slippery=False"], "write true, false or null (JSON), not 'False'"),
        (["--world", "gym:FrozenLake-v1:is_slippery=None"], "not 'None'"),
        (["--world", "gym:FrozenLake-v1:render_mode=human"], "render_mode is not taken"),
        (["--world", CLIFF, "--algo", "mbs-rmax", "--rmax-r", "1e308"], "within ±1e+09"),
        (["--world", CLIFF, "--algo", "mbs-rmax", "--rmax-r", "-1e10"], "within ±1e+09"),
    ],
)
def test_bad_gym_world_is_one_line_and_exit_2(flags, fragment, tmp_path, capsys):
    rc, _, err = cli(["run", *flags, "--episodes", "1", "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2
    assert err.count("\n") == 1 and fragment in err, err
    assert not (tmp_path / "r.json").exists()


def test_without_gymnasium_a_gym_world_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # import gymnasium -> ImportError
    rc, _, err = cli(["run", "--world", CLIFF, "--out", str(tmp_path / "r.json")], capsys)
    assert rc == 2 and err.count("\n") == 1
    assert "needs Gymnasium, which is not installed" in err and "dsarsa[gym]" in err


def test_keyword_values_are_json_scalars_or_strings():
    assert parse_spec('gym:X-v0:a=1,b=-2.5,c=true,d=null,e=8x8,f="q",g=1e3') == (
        "X-v0",
        {"a": 1, "b": -2.5, "c": True, "d": None, "e": "8x8", "f": "q", "g": 1000.0},
    )


def test_mbs_rmax_takes_r_max_from_the_env_or_the_flag(tmp_path, capsys):
    lake, _ = run_json(
        tmp_path, capsys, "--world", LAKE, "--delay", "1", "--algo", "mbs-rmax", "--episodes", "3", "--runs", "1"
    )
    assert lake["config"]["rmax_r"] is None and make_world(LAKE).r_max == 1.0
    cliff, _ = run_json(
        tmp_path,
        capsys,
        "--world",
        CLIFF,
        "--delay",
        "1",
        "--algo",
        "mbs-rmax",
        "--rmax-r",
        "-1",
        "--episodes",
        "2",
        "--runs",
        "1",
    )
    assert cliff["config"]["rmax_r"] == -1.0 and len(cliff["runs"][0]["episode_returns"]) == 2


# -- the wrapper -------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore:.*different from the unwrapped version")
@pytest.mark.parametrize("delay", [3, "4@0,1@50", 0])
def test_action_delay_passes_gymnasiums_env_checker(delay):
    check_env(ActionDelay(gym.make("CliffWalking-v1"), delay=delay), skip_render_check=True)
    check_env(ActionDelay(gym.make("Taxi-v4"), delay=delay, prefill=2), skip_render_check=True)


def test_action_delay_applies_each_action_k_steps_later():
    k, prefill = 3, 0
    env = ActionDelay(gym.make("CliffWalking-v1"), delay=k, prefill=prefill)
    raw = gym.make("CliffWalking-v1")
    env.reset(seed=1)
    raw.reset()
    rng = np.random.default_rng(5)
    sent = [int(a) for a in rng.integers(4, size=40)]
    applied = [prefill] * k + sent
    for n, a in enumerate(sent):
        obs, reward, term, trunc, info = env.step(a)
        want = raw.step(applied[n])
        assert (obs, reward, term, trunc) == want[:4]
        assert info["lag"] == (-1 if n < k else k)
        if term:
            break


def test_action_delay_refuses_what_it_cannot_do():
    with pytest.raises(ConfigError, match="prefill hold needs a stay action"):
        ActionDelay(gym.make("CliffWalking-v1"), delay=1, prefill="hold")
    with pytest.raises(ConfigError, match="observation space must be Discrete"):
        ActionDelay(gym.make("CartPole-v1"), delay=1)
    with pytest.raises(ConfigError, match="--delay must be >= 0"):
        ActionDelay(gym.make("CliffWalking-v1"), delay=-1)
    env = ActionDelay(gym.make("CliffWalking-v1"), delay=1)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="not in Discrete"):
        env.step(7)


# -- the agents' API ----------------------------------------------------------------------


def api_run(env_id: str, kwargs: dict, delay, algo: str, episodes: int, seed: int, **settings):
    """The README's loop."""
    env = ActionDelay(gym.make(env_id, **kwargs), delay=delay)
    agent = make_agent(algo, env, seed=seed, **settings)
    obs, info = env.reset(seed=seed)
    for _ in range(episodes):
        reward, terminated, truncated = 0.0, False, False
        while (action := agent.act(obs, reward, terminated, truncated)) is not None:
            obs, reward, terminated, truncated, info = env.step(action)
        obs, info = env.reset()
    return agent


@pytest.mark.parametrize(
    "algo, settings, flags",
    [
        ("dsarsa-x", {"kmax": 5}, ["--kmax", "5"]),
        ("dsarsa-k", {"k": 3}, []),
        ("sarsa", {}, []),
        ("dsarsa", {"k": 3}, []),
        ("mbs-rmax", {"k": 3, "rmax_r": 0.0}, ["--rmax-r", "0"]),
        (
            "dsarsa-x",
            {"kmax": 4, "policy": "softmax:2", "alpha": 0.2, "gamma": 0.9, "lam": 0.7},
            ["--kmax", "4", "--policy", "softmax:2", "--alpha", "0.2", "--gamma", "0.9", "--lam", "0.7"],
        ),
    ],
)
def test_the_api_loop_equals_dsarsa_run(algo, settings, flags, tmp_path, capsys):
    seed, episodes = 11, 12
    data, _ = run_json(
        tmp_path,
        capsys,
        "--world",
        CLIFF + ":max_episode_steps=400",
        "--delay",
        "3",
        "--algo",
        algo,
        *flags,
        "--episodes",
        str(episodes),
        "--runs",
        "1",
        "--seed",
        str(seed),
    )
    run = data["runs"][0]
    agent = api_run("CliffWalking-v1", {"max_episode_steps": 400}, 3, algo, episodes, seed, **settings)
    r = agent.record
    assert sum(r.episode_lengths) > 200
    assert (r.episode_returns, r.episode_lengths) == (run["episode_returns"], run["episode_lengths"])
    if algo == "dsarsa-x":
        assert r.predicted_delay == run["predicted_delay"]


def test_the_api_loop_equals_dsarsa_run_with_a_time_limit_and_kwargs(tmp_path, capsys):
    data, _ = run_json(
        tmp_path,
        capsys,
        "--world",
        LAKE + ",max_episode_steps=30",
        "--delay",
        "2",
        "--algo",
        "dsarsa-x",
        "--kmax",
        "3",
        "--episodes",
        "20",
        "--runs",
        "1",
    )
    agent = api_run(
        "FrozenLake-v1",
        {"map_name": "8x8", "is_slippery": False, "max_episode_steps": 30},
        2,
        "dsarsa-x",
        20,
        0,
        kmax=3,
    )
    assert agent.record.episode_lengths == data["runs"][0]["episode_lengths"]
    assert agent.record.predicted_delay == data["runs"][0]["predicted_delay"]


def test_make_agent_refuses_bad_settings_and_act_bad_observations():
    env = gym.make("CliffWalking-v1")
    with pytest.raises(ConfigError, match="dsarsa-k needs k"):
        make_agent("dsarsa-k", env)
    with pytest.raises(ConfigError, match="unknown settings \\['delay'\\]"):
        make_agent("dsarsa-x", env, delay=3)
    with pytest.raises(ConfigError, match="--kmax must be >= 0"):
        make_agent("dsarsa-x", env, kmax=-1)
    with pytest.raises(ConfigError, match="must be Discrete"):
        make_agent("sarsa", gym.make("CartPole-v1"))
    with pytest.raises(ConfigError, match="needs R_max"):
        make_agent("mbs-rmax", env, k=1)
    agent = make_agent("sarsa", n_states=4, n_actions=2)
    with pytest.raises(ValueError, match="not a state"):
        agent.act(4)
    with pytest.raises(ValueError, match="not a state"):
        agent.act(1.5)
    assert agent.act(3) in (0, 1)
    with pytest.raises(ValueError, match="reward must be finite"):
        agent.act(2, float("nan"))


def test_the_docs_example_runs(capsys):
    runpy.run_path(str(ROOT / "docs" / "example_api.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "predicted delay 3 on" in out, out


def test_a_negative_number_in_any_float_form_is_a_value(tmp_path, capsys):
    data, _ = run_json(
        tmp_path,
        capsys,
        "--world",
        CLIFF,
        "--algo",
        "mbs-rmax",
        "--rmax-r",
        "-1e3",
        "--delay",
        "1",
        "--episodes",
        "1",
        "--max-steps",
        "50",
        "--runs",
        "1",
    )
    assert data["config"]["rmax_r"] == -1000.0


def test_the_summary_names_every_default_it_used(tmp_path, capsys):
    _, text = run_json(
        tmp_path, capsys, "--world", CLIFF, "--delay", "1", "--algo", "dsarsa-x", "--max-steps", "30", "--runs", "1"
    )
    assert ("α=0.5, γ=0.95, λ=0.5, policy=egreedy:0.05, kmax=7, 100 episodes: dsarsa's generic defaults") in text
    _, text = run_json(
        tmp_path,
        capsys,
        "--world",
        CLIFF,
        "--delay",
        "1",
        "--algo",
        "mbs-rmax",
        "--rmax-r",
        "0",
        "--gamma",
        "0.9",
        "--episodes",
        "1",
        "--max-steps",
        "30",
        "--runs",
        "1",
    )
    assert "generic defaults" not in text  # γ given; α, λ, policy do not apply


class _Breaks(gym.Env):
    """A Discrete env whose step fails after `after` steps in all, over every instance (the
    failure a run must report)."""

    observation_space = gym.spaces.Discrete(3)
    action_space = gym.spaces.Discrete(2)
    steps = 0

    def __init__(self, after: int = 30):
        self.after = after

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        _Breaks.steps += 1
        if _Breaks.steps > self.after:
            raise RuntimeError("the simulator crashed")
        return int(self.np_random.integers(3)), -1.0, False, False, {}


gym.register("DsarsaTestBreaks-v0", entry_point=_Breaks, max_episode_steps=10)


def test_an_env_failing_while_it_runs_is_one_line_and_the_finished_runs_are_kept(tmp_path, capsys):
    out = tmp_path / "r.json"
    _Breaks.steps = 0  # a run is 2 episodes of 10 steps: run 1 fails
    rc, _, err = cli(
        [
            "run",
            "--world",
            "gym:DsarsaTestBreaks-v0:after=25",
            "--algo",
            "sarsa",
            "--episodes",
            "2",
            "--runs",
            "3",
            "--jobs",
            "1",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert rc == 2 and err.count("\n") == 1, err
    assert "gym:DsarsaTestBreaks-v0:after=25: env.step failed: RuntimeError: the simulator crashed" in err
    assert "wrote 1 finished run(s) of 3" in err
    data = json.loads(out.read_text())
    assert len(data["runs"]) == 1 and data["runs"][0]["episode_lengths"] == [10, 10]
    assert data["incomplete"] is True


def test_the_master_is_told_the_spaces_and_keeps_no_gymnasium_env(monkeypatch):
    from dsarsa.common.protocols import Spaces
    from dsarsa.envsvc import build
    from dsarsa.envsvc.gymworld import GymWorld

    closed = []
    monkeypatch.setattr(GymWorld, "close", lambda self: closed.append(self.name))
    cfg = RunConfig(world="gym:Taxi-v4", delay="1", algo="dsarsa-x", kmax=2).resolve()
    assert build.world_spaces(cfg) == Spaces(500, 6, None)
    cfg = RunConfig(world="gym:FrozenLake-v1", delay="1", algo="mbs-rmax", slip=0.1).resolve()
    assert build.world_spaces(cfg) == Spaces(16, 4, 1.0)
    assert closed == ["gym:Taxi-v4", "gym:FrozenLake-v1"]  # made, read and closed
    cliff = build.make_world("cliff")
    assert build.world_spaces(RunConfig(world="cliff").resolve()) == Spaces(
        cliff.n_states, cliff.n_actions, cliff.r_max
    )


def test_action_delay_is_strict_about_its_inputs_and_passes_the_envs_info():
    env = ActionDelay(gym.make("FrozenLake-v1"), delay=1, prefill=0)
    obs, info = env.reset(seed=0)
    assert info == {"prob": 1}  # FrozenLake's own info
    for bad in (True, 1.0, 4, -1, np.array([1]), None, "1"):
        with pytest.raises(ValueError, match="is not in Discrete"):
            env.step(bad)
    obs, reward, term, trunc, info = env.step(np.int64(1))
    assert set(info) == {"prob", "lag"} and info["lag"] == -1
    for bad in (1.5, True, -1):
        with pytest.raises(ConfigError, match="seed must be an int >= 0"):
            env.reset(seed=bad)
    with pytest.raises(ConfigError, match="delay must be an int or a schedule"):
        ActionDelay(gym.make("FrozenLake-v1"), delay=True)
    env = ActionDelay(gym.make("FrozenLake-v1", is_slippery=False), delay=0)
    env.reset(seed=0)
    while not env.step(0)[2] and not env._over:  # LEFT until the time limit
        pass
    with pytest.raises(RuntimeError, match="after the episode ended: call reset"):
        env.step(0)
    env.reset()
    env.step(0)


def test_make_agent_checks_sizes_types_and_rewards_as_the_cli_does():
    with pytest.raises(ConfigError, match="model too large"):
        make_agent("dsarsa-x", n_states=10**9, n_actions=4, kmax=15)
    with pytest.raises(ConfigError, match="model too large"):
        make_agent("mbs-rmax", n_states=10**5, n_actions=4, k=1, rmax_r=0.0)
    with pytest.raises(ConfigError, match="must be integers >= 1"):
        make_agent("sarsa", n_states=2.5, n_actions=2)
    agent = make_agent("sarsa", n_states=4, n_actions=2)
    for bad in (True, 2.0, "1", np.float64(1)):
        with pytest.raises(ValueError, match="not a state"):
            agent.act(bad)
    agent.act(np.int64(1))
    for bad in (1e10, float("inf"), "3", True):
        with pytest.raises(ValueError, match="reward must be"):
            agent.act(2, bad)
    assert agent.act(2, -1e9) in (0, 1)
