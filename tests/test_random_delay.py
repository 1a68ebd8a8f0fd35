"""Random delays (beyond the paper): `--delay LO-HI` and `--delay K:P,...`, the ordered
link's rule computed by hand, reproducibility, and the env's measured lags."""

from __future__ import annotations

import pytest

from dsarsa.common.config import DelayDistribution, RunConfig, parse_delay
from dsarsa.common.errors import ConfigError
from dsarsa.deploy.compose import run_once
from dsarsa.envsvc.delayline import DelayLine
from tests.conftest import HANG_CAP
from tests.test_distributed import reference, standard, up  # noqa: F401  (up: the fixture)


class Scripted:
    """A Generator stand-in whose integers() returns the scripted draws, in order."""

    def __init__(self, draws):
        self.draws = list(draws)

    def integers(self, n):
        d = self.draws.pop(0)
        assert 0 <= d < n
        return d


def test_the_two_forms_parse_and_name_their_most_likely_delay():
    u = parse_delay("3-7")
    assert isinstance(u, DelayDistribution) and u.ks == (3, 4, 5, 6, 7) and str(u) == "3-7"
    assert u.initial == 3 and u.max_delay == 7  # all equal: the smallest
    p = parse_delay("7:0.1,3:0.1,4:0.2,5:0.4,6:0.2")
    assert p.ks == (3, 4, 5, 6, 7) and p.ps == (0.1, 0.2, 0.4, 0.2, 0.1)
    assert p.initial == 5 and str(p) == "3:0.1,4:0.2,5:0.4,6:0.2,7:0.1"
    assert str(parse_delay("5")) == "5" and str(parse_delay("5@0,2@1500")) == "5@0,2@1500"


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("7-3", "0 <= LO < HI"),
        ("-1-3", "0 <= LO < HI"),
        ("a-b", "0 <= LO < HI"),
        ("3-5000", "HI <= 1000"),
        ("3:0.5,4:0.4", "must sum to 1, got 0.9"),
        ("3:0.5,3:0.5", "names each K once"),
        ("3:x", "0 < P <= 1"),
        ("3:0,4:1", "0 < P <= 1"),
        ("3:nan", "0 < P <= 1"),
        ("-2", "must be >= 0"),
    ],
)
def test_a_bad_random_delay_is_one_line_naming_the_rule(text, fragment):
    with pytest.raises(ConfigError, match=fragment.replace("(", r"\(")):
        RunConfig(world="cliff", delay=text, steps=10).resolve()


def test_the_ordered_links_rule_by_hand():
    """Delays 3,1,5,2,2,1,1,1 for commands 0..7 (actions 10+n), prefill hold:
    arrivals 3,3,7,7,7,7,7,8. Command 1 arrives at 3 with command 0, which it overtakes;
    it is held at 4..6; commands 2..6 arrive at 7, and 6, the newest, is applied. The
    line draws two commands ahead, and its draws go on across episodes: the next
    episode's first command takes the ninth draw (5)."""
    dist = parse_delay("1-5")
    line = DelayLine(dist, "hold", 20, Scripted(d - 1 for d in (3, 1, 5, 2, 2, 1, 1, 1, 5, 1)))
    got = [line.send(10 + n, n, n) for n in range(8)]
    assert got == [(None, None)] * 3 + [(11, 1)] * 4 + [(16, 6)]
    line.reset()  # a new episode: nothing in flight, nothing held
    line.rng = Scripted([0] * 6)  # delay 1 for commands 2.. of the new episode
    # arrivals 5 (the ninth draw), 5 (the tenth), then max(n + 1, 5): 4 is the newest at 5
    assert [line.send(30 + n, n, 8 + n) for n in range(6)] == [(None, None)] * 5 + [(34, 4)]


def test_a_diagnostic_is_told_the_arrivals_of_the_commands_in_flight_and_the_next_two():
    """Delays 3,1,5,2 (commands 0..3): before command 2 is sent, command 1 is in flight
    (arriving at 3, with 0 which it overtakes), and commands 2 and 3 will arrive at 7 and 7."""
    line = DelayLine(parse_delay("1-5"), "hold", 20, Scripted(d - 1 for d in (3, 1, 5, 2, 2, 1)))
    for n in range(2):
        line.send(10 + n, n, n)
    assert line.arrivals_ahead(2) == {0: 3, 1: 3, 2: 7, 3: 7}
    line.send(12, 2, 2)  # telling changed no draw: the rule of the test above holds on
    assert line.send(13, 3, 3) == (11, 1)


def test_a_random_delay_run_is_reproducible_and_its_lags_are_measured():
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=7, delay="3-7", steps=2000, runs=1).resolve()
    a, b = run_once(cfg, 0), run_once(cfg, 0)
    assert a.record.step_rewards == b.record.step_rewards and a.lags == b.lags
    arrived = [lag for lag in a.lags if lag >= 0]
    assert arrived and min(arrived) >= 3  # never sooner than its draw
    assert max(arrived) <= 7  # the next command arrives within the largest delay
    sent = [g - lag for g, lag in enumerate(a.lags) if lag >= 0]
    assert any(x == y for x, y in zip(sent, sent[1:]))  # held while nothing newer came
    assert len(set(sent)) < sent[-1] - sent[0] + 1  # some commands overtaken, never applied
    assert a.lags[:3] == [-1, -1, -1]  # before the first arrival: the prefill
    other = run_once(
        RunConfig(world="cliff", algo="dsarsa-x", kmax=7, delay="3-7", steps=2000, runs=1, seed=1).resolve(), 0
    )
    assert other.lags != a.lags


def test_a_known_delay_learner_is_told_the_most_likely_delay():
    cfg = RunConfig(world="cliff", algo="dsarsa-k", delay="3:0.1,4:0.2,5:0.4,6:0.2,7:0.1", steps=10).resolve()
    assert cfg.k == 5


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_up_with_a_random_delay_equals_run(up):  # noqa: F811
    flags = ("--world", "cliff", "--algo", "dsarsa-x", "--kmax", "7", "--delay", "3-7", "--steps", "600", "--runs", "1")
    u = up(*flags, "--insecure")
    rc, data = u.finish()
    assert rc == 0, u.dump()
    assert standard(data) == standard(reference(*flags)), u.dump()
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=7, delay="3-7", steps=600, runs=1).resolve()
    assert data["runs"][0]["env_lags"] == run_once(cfg, 0).lags


def test_a_random_delay_run_is_plotted_with_its_band(tmp_path):
    pytest.importorskip("matplotlib")
    from dsarsa.deploy.cli import main

    out = tmp_path / "r.json"
    argv = ["run", "--world", "cliff", "--delay", "3-7", "--kmax", "7", "--steps", "300", "--runs", "1"]
    assert main([*argv, "--out", str(out)]) == 0
    assert main(["plot", str(out), "--out", str(tmp_path / "r.png")]) == 0
    assert (tmp_path / "r.png").stat().st_size > 0
