"""The acknowledged command (`--ack`): the env's ack on each observation, carried by the
master's Feedback, the wire, the journal and its replay; and its absence without the flag."""

from __future__ import annotations

from dataclasses import replace

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsarsa.common import journal as J
from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.common.link import Latency
from dsarsa.common.messages import NO_ACK, NO_ACTION, Command, Feedback, Observation, Proposal
from dsarsa.common.seeding import run_seed
from dsarsa.common.wire import (
    KINDS,
    SCHEMA,
    Drop,
    EpisodeStart,
    Keys,
    Limits,
    Message,
    Replay,
    Start,
    decode,
    encode,
)
from dsarsa.deploy.compose import replay_learner, run_once
from dsarsa.deploy.runargs import ArgumentParser, add_run_arguments, config_from_args
from dsarsa.deploy.up import run_flags
from dsarsa.envsvc.build import apply_request, build_env, replay_env, world_spaces
from dsarsa.envsvc.service import EnvService
from dsarsa.master.replay import replay
from tests.conftest import HANG_CAP, NoLink, Outbox
from tests.test_distributed import run_equal, up  # noqa: F401  (up: the fixture)

RID = "t-ack"
LIM = Limits(n_states=40, n_actions=4, kmax=15)
OBS, FB = KINDS.index(Observation), KINDS.index(Feedback)
RANDOM = dict(world="cliff", delay="3-7", algo="dsarsa-r", kmax=10, steps=200)


def drive(env, steps: int, seed: int = 0) -> list[Observation]:
    """One episode of `steps` lock-step commands of seeded random actions: its observations."""
    rng = np.random.default_rng(seed)
    out = [env.reset(0)]
    for n in range(steps):
        out.append(env.step(Command(0, n, int(rng.integers(env.world.n_actions)))))
    return out


# -- the env core -----------------------------------------------------------------------


def test_a_random_delays_acks_are_the_sent_step_of_the_command_applied_and_none_without_ack():
    cfg = RunConfig(**RANDOM, ack=True).resolve()
    env = build_env(cfg, 3)
    obs = drive(env, 199)
    lags = env.lags
    assert obs[0].ack == NO_ACK
    for n in range(1, len(obs)):  # observation n: the command applied at step n-1, sent lag steps before
        lag = lags[n - 1]
        assert obs[n].ack == (n - 1 - lag if lag >= 0 else NO_ACK), n
    assert len(set(lags) - {-1}) > 1 and lags.count(-1) >= 3  # a random delay, with its prefill

    off = build_env(RunConfig(**RANDOM).resolve(), 3)
    plain = drive(off, 199)
    assert [o.ack for o in plain] == [NO_ACK] * len(plain)
    assert off.lags == lags and [o.state for o in plain] == [o.state for o in obs]  # the ack changes nothing else


def test_a_constant_delay_2_acks_step_n_minus_3_from_step_3_of_every_episode():
    cfg = RunConfig(world="wmaze", delay="2", ack=True, algo="dsarsa-k", episodes=2, max_steps=8).resolve()
    env = build_env(cfg, 0)
    for episode in range(2):
        acks = [env.reset(episode).ack]
        n = 0
        while True:
            o = env.step(Command(episode, n, n % 4))
            acks.append(o.ack)
            n += 1
            if o.done or o.truncated:
                break
        assert len(acks) >= 4
        assert acks == [NO_ACK, NO_ACK, NO_ACK] + [m - 1 - 2 for m in range(3, len(acks))], episode


def test_in_real_time_the_ack_is_the_step_of_the_request_applied_not_the_envs_step():
    """Under --tick-ms the env steps with the newest command it has, made for an earlier
    step: apply_request acks that command's own step."""
    cfg = RunConfig(world="cliff", delay="2", ack=True, algo="dsarsa-r", kmax=3, steps=100).resolve()
    env = build_env(cfg, 0)
    newest = [0, 0, 1, 1, 1, 3, 4, 4, 6, 6, 9, 9]  # the command step each tick applies
    cs: list[int] = []
    ap: list[int] = []
    assert apply_request(env, EpisodeStart(0), cs, ap).ack == NO_ACK
    acks = [apply_request(env, Command(0, s, s % 3), cs, ap).ack for s in newest]
    assert acks == [NO_ACK, NO_ACK] + newest[:-2]  # delay 2: tick i applies what tick i-2 sent
    assert cs == newest and ap == list(range(len(newest)))

    lock_step = build_env(cfg, 0)
    lock_step.reset(0)
    assert [lock_step.step(Command(0, i, s % 3)).ack for i, s in enumerate(newest)] == [NO_ACK, NO_ACK] + list(
        range(len(newest) - 2)
    )


def test_the_real_time_env_service_sends_the_acks_of_the_commands_it_applied():
    cfg = RunConfig(world="cliff", delay="2", ack=True, algo="dsarsa-r", kmax=3, steps=100).resolve()
    keys, out = Keys(RID), Outbox()
    svc = EnvService(keys, out, NoLink(), 5.0, Latency())
    sp = world_spaces(cfg)
    svc.handle(keys.start, encode(RID, 0, Start(7, cfg.to_dict(), (sp.n_states, sp.n_actions, sp.r_max))))
    svc.handle(keys.episode, encode(RID, 0, EpisodeStart(0)))
    newest = [0, 0, 1, 1, 1, 3, 4, 4, 6, 6]
    for i, s in enumerate(newest):
        if i == 0 or s != newest[i - 1]:
            svc.handle(keys.cmd, encode(RID, 0, Command(0, s, 1)))
        svc.on_tick(float(i))
    lim = Limits(sp.n_states, sp.n_actions, 3)
    got = [decode(p, RID, lim) for k, p in out.sent if k == keys.obs]
    assert all(isinstance(m, Message) for m in got)
    obs = [m.body for m in got if isinstance(m, Message)]
    assert [o.step for o in obs] == list(range(len(newest) + 1))
    assert [o.ack for o in obs] == [NO_ACK, NO_ACK, NO_ACK] + newest[:-2]
    assert svc.command_steps == newest and not any(svc.drop.counts.values())


# -- the wire ---------------------------------------------------------------------------


def _raw(code: int, *fields) -> bytes:
    return msgpack.packb([SCHEMA, RID, code, 0, *fields], use_bin_type=True)


def test_step_messages_with_an_ack_round_trip_and_without_one_encode_as_before():
    for body in (Observation(0, 5, 3, -1.0, False, False, 2), Feedback(0, 5, 1, -1.0, 3, False, True, 4)):
        for lim in (LIM, None):
            assert decode(encode(RID, 0, body), RID, lim) == Message(0, body)
    obs, fb = Observation(1, 5, 3, -1.0, True, False), Feedback(1, 5, 1, -1.0, 3, True, False)
    assert encode(RID, 0, obs) == _raw(OBS, 1, 5, 3, -1.0, True, False)
    assert encode(RID, 0, fb) == _raw(FB, 1, 5, 1, -1.0, 3, True, False)
    assert encode(RID, 0, Observation(1, 5, 3, -1.0, True, False, 0)) == _raw(OBS, 1, 5, 3, -1.0, True, False, 0)
    for lim in (LIM, None):
        assert decode(encode(RID, 0, obs), RID, lim) == Message(0, obs)
        assert decode(encode(RID, 0, fb), RID, lim) == Message(0, fb)


@settings(max_examples=200)
@given(st.integers(0, 2**31), st.integers(0, 2**31), st.integers(0, 39), st.integers(0, 3), st.data())
def test_any_step_message_with_or_without_an_ack_round_trips(ep, step, s, a, data):
    ack = data.draw(st.integers(0, step - 1)) if step and data.draw(st.booleans()) else NO_ACK
    action = NO_ACTION if step == 0 else a
    for body in (Observation(ep, step, s, 0.5, False, True, ack), Feedback(ep, step, action, 0.5, s, True, False, ack)):
        assert decode(encode(RID, 0, body), RID, LIM) == Message(0, body)
        assert decode(encode(RID, 0, body), RID) == Message(0, body)


@pytest.mark.parametrize(
    "ack, step, reason",
    [
        (-1, 5, "range"),  # NO_ACK is an absent field, never a sent one
        (-2, 5, "range"),
        (5, 5, "range"),  # the command applied at step 4 was sent at 4 or before
        (6, 5, "range"),
        (0, 0, "range"),  # step 0 is a reset: nothing applied
        (True, 5, "type"),
        (2.0, 5, "type"),
        (None, 5, "type"),
        ("2", 5, "type"),
    ],
)
def test_a_forged_ack_is_dropped_with_its_reason(ack, step, reason):
    action = NO_ACTION if step == 0 else 1
    for data in (_raw(OBS, 0, step, 3, -1.0, False, False, ack), _raw(FB, 0, step, action, -1.0, 3, False, False, ack)):
        for lim in (LIM, None):
            got = decode(data, RID, lim)
            assert isinstance(got, Drop) and got.reason == reason, (got, lim)
            assert "ack" in got.detail
    if step:  # the same ack on a Replay's entry, at step 1
        forged = msgpack.unpackb(encode(RID, 0, Replay(0, 0, True, [Feedback(0, 1, 1, -1.0, 3, False, False, 0)])))
        forged[-1][0][-1] = ack
        for lim in (LIM, None):
            got = decode(msgpack.packb(forged, use_bin_type=True), RID, lim)
            assert isinstance(got, Drop) and got.reason == reason, (got, lim)


def test_a_run_without_acks_drops_any_ack_even_an_honest_looking_one():
    """Without --ack nothing about the delay crosses the link: a well-formed ack in a run
    without acks (a lying env or master) is dropped, on both message kinds and in a Replay."""
    off = replace(LIM, acks=False)
    for data in (_raw(OBS, 0, 5, 3, -1.0, False, False, 2), _raw(FB, 0, 5, 1, -1.0, 3, False, False, 2)):
        got = decode(data, RID, off)
        assert isinstance(got, Drop) and got.reason == "range" and "without --ack" in got.detail
        assert not isinstance(decode(data, RID, LIM), Drop)  # the same message where acks are on
    rep = encode(RID, 0, Replay(0, 0, True, [Feedback(0, 1, 1, -1.0, 3, False, False, 0)]))
    got = decode(rep, RID, off)
    assert isinstance(got, Drop) and got.reason == "range"
    plain = encode(RID, 0, Feedback(0, 5, 1, -1.0, 3))
    assert decode(plain, RID, off).body == Feedback(0, 5, 1, -1.0, 3)


def test_one_field_too_many_is_malformed():
    assert decode(_raw(OBS, 0, 5, 3, -1.0, False, False, 2, 2), RID, LIM) == Drop(
        "malformed", "Observation takes 6 or 7 fields, got 8"
    )
    got = decode(_raw(FB, 0, 5, 1, -1.0, 3, False, False, 2, 2), RID, LIM)
    assert isinstance(got, Drop) and got.reason == "malformed"


def test_a_replay_carries_each_entrys_ack_when_it_has_one():
    fbs = [
        Feedback(0, 0, NO_ACTION, 0.0, 3),
        Feedback(0, 1, 2, -1.0, 3),
        Feedback(0, 2, 2, -1.0, 4, ack=0),
        Feedback(0, 3, 1, -1.0, 5, ack=2),
    ]
    rep = Replay(2, 0, True, fbs)
    raw = msgpack.unpackb(encode(RID, 0, rep))
    assert [len(e) for e in raw[-1]] == [7, 7, 8, 8]
    for lim in (LIM, None):
        assert decode(encode(RID, 0, rep), RID, lim) == Message(0, rep)


# -- the journal ------------------------------------------------------------------------


def test_journal_step_records_carry_the_ack_as_an_eighth_field_only_when_there_is_one(tmp_path):
    path = tmp_path / "j.dsj"
    w = J.JournalWriter.create(path, J.Header("test", {}, 0, None, "2025-01-01T00:00:00Z"))
    steps = [
        J.Step(Feedback(0, 0, NO_ACTION, 0.0, 1), [Proposal(0, 0, 3, 1, 0.0)], Command(0, 0, 1), 3),
        J.Step(Feedback(0, 1, 1, -1.0, 1), [Proposal(0, 1, 3, 2, 0.5)], Command(0, 1, 2), 3),
        J.Step(Feedback(0, 2, 2, -1.0, 2, ack=0), [Proposal(0, 2, 3, 0, 0.5)], Command(0, 2, 0), 3),
        J.Step(Feedback(0, 3, 0, -1.0, 2, True, False, 1), [], None, None),
    ]
    for s in steps:
        w.step(s.feedback, s.proposals, s.proposals[0] if s.proposals else None)
    w.close()
    got, _ = J.read_all(path)
    assert got[1:-1] == steps
    maps = [msgpack.unpackb(p) for p in _payloads(path.read_bytes())]
    assert [len(m["fb"]) for m in maps if m["type"] == "step"] == [7, 7, 8, 8]


def _payloads(data: bytes) -> list[bytes]:
    out, off = [], 0
    while off + 8 <= len(data):
        length = int.from_bytes(data[off : off + 4], "little")
        out.append(data[off + 8 : off + 8 + length])
        off += 8 + length
    return out


@pytest.mark.parametrize("ack", [3, -1, True, 1.0])
def test_a_journaled_ack_that_is_no_step_before_its_feedback_is_refused(tmp_path, ack):
    path = tmp_path / "j.dsj"
    J.JournalWriter.create(path, J.Header("test", {}, 0)).close()
    bad = {"type": "step", "fb": [0, 3, 1, -1.0, 2, False, False, ack], "proposals": [], "command": None}
    with path.open("ab") as f:
        f.write(J.frame(msgpack.packb(bad, use_bin_type=True)))
    with pytest.raises(ConfigError, match="whole but malformed"):
        J.read_all(path)


# -- whole runs -------------------------------------------------------------------------


def ack_run(ack: bool, steps: int = 600):
    cfg = RunConfig(world="cliff", delay="3-7", algo="dsarsa-r", kmax=7, steps=steps, runs=1, ack=ack).resolve()
    seen: list[Feedback] = []
    out = run_once(cfg, 0, observers=[lambda fb, proposals, chosen: seen.append(fb)])
    return cfg, out, seen


def test_dsarsa_r_reads_the_acks_its_run_carries_and_the_env_is_the_same_without_them():
    _, on, fb_on = ack_run(True)
    _, off, fb_off = ack_run(False)
    assert on.lags == off.lags  # the same delay draws, whatever the learner does
    assert [fb.ack for fb in fb_on] == [NO_ACK] + [n - 1 - g if g >= 0 else NO_ACK for n, g in enumerate(on.lags, 1)]
    assert all(fb.ack == NO_ACK for fb in fb_off)
    assert [fb.action for fb in fb_on] != [fb.action for fb in fb_off]  # the acks are read


def test_a_journal_with_acks_replays_to_its_run_and_its_learners_proposals(tmp_path):
    """The journal of a run with acks, written as the master writes it, folds back: the
    master remakes each journaled Feedback, ack included, and dsarsa-r's proposals."""
    cfg, _, _ = ack_run(True, steps=300)
    path = tmp_path / "j.dsj"
    w = J.JournalWriter.create(path, J.Header(RID, cfg.to_dict(), cfg.seed))
    seed = run_seed(cfg.seed, 0)
    w.run(0, seed)

    def journal(fb, proposals, chosen):
        if fb.step == 0:
            w.episode(fb.episode)
        w.step(fb, proposals, chosen)

    out = run_once(cfg, 0, observers=[journal])
    w.end(0, len(out.record.predicted_delay), len(out.record.episode_lengths))
    w.close()
    steps = [r for r in J.read_all(path)[0] if isinstance(r, J.Step)]
    assert sum(s.feedback.ack != NO_ACK for s in steps) > 250
    got = replay(path, replay_learner, replay_env)
    assert got.mismatch is None
    assert got.checked == len(steps) - 1  # the run's last Feedback asks for no proposal
    assert got.outputs[0].record == out.record and got.env[0][0] == out.lags


# -- the command line -------------------------------------------------------------------

FLAGS = ("--world", "cliff", "--delay", "3-7", "--algo", "dsarsa-r", "--kmax", "7", "--ack", "--steps", "600")


def test_the_ack_flag_sets_the_config_and_is_passed_on_to_the_master():
    p = ArgumentParser()
    add_run_arguments(p)
    args = p.parse_args([*FLAGS, "--out", "x.json"])
    assert config_from_args(args).ack is True
    assert config_from_args(p.parse_args([*FLAGS[:-3], *FLAGS[-2:], "--out", "x.json"])).ack is False
    flags = run_flags(args)
    assert "--ack" in flags and "True" not in flags
    assert "--ack" not in run_flags(p.parse_args([*FLAGS[:-3], *FLAGS[-2:], "--out", "x.json"]))
    assert config_from_args(p.parse_args([*flags, "--out", "x.json"])) == config_from_args(args)


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_dsarsa_r_with_acks_under_up_equals_run_and_its_journal_carries_the_acks(up, tmp_path):  # noqa: F811
    run_equal(up, *FLAGS, "--runs", "1")
    _, _, seen = ack_run(True)
    steps = [r for r in J.read_all(tmp_path / "out.run" / J.FILE_NAME)[0] if isinstance(r, J.Step)]
    assert [s.feedback for s in steps] == seen  # what crossed the bus, acks included
