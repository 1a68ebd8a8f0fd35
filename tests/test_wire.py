"""The wire protocol: round trips of every kind, and hostile bytes never raise."""

from __future__ import annotations

import logging
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dsarsa.common.errors import ConfigError
from dsarsa.common.messages import NO_ACTION, Command, Feedback, Observation, Proposal
from dsarsa.common.wire import (
    KINDS,
    MAX_ANSWERS,
    MAX_MESSAGE,
    MAX_NOTE,
    MAX_REWARD,
    REPLAY_PART,
    REPORT_PART,
    SCHEMA,
    Ack,
    Answers,
    Drop,
    DropReport,
    End,
    EnvReplay,
    EnvReport,
    EpisodeStart,
    Keys,
    Limits,
    Message,
    Ready,
    Replay,
    RouterNote,
    Start,
    Stop,
    answers_bound,
    decode,
    encode,
    report_parts,
)
from tests.conftest import NoLink, Outbox

RID = "t-1"
LIM = Limits(n_states=40, n_actions=4, kmax=15)
nat = st.integers(0, 2**31)
reward = st.floats(-MAX_REWARD, MAX_REWARD, allow_nan=False, width=64)
state = st.integers(0, LIM.n_states - 1)
action = st.integers(0, LIM.n_actions - 1)
scalar = st.one_of(st.none(), st.booleans(), st.integers(-(2**40), 2**40), reward, st.text(max_size=20))
ints = st.lists(st.integers(-1, 10**6), max_size=30)
drops = st.dictionaries(st.sampled_from(["malformed", "stale", "range"]), nat, max_size=3)


@st.composite
def feedback(draw):
    step = draw(nat)
    a = NO_ACTION if step == 0 else draw(action)
    return Feedback(draw(nat), step, a, draw(reward), draw(state), draw(st.booleans()), draw(st.booleans()))


bodies = st.one_of(
    st.builds(Observation, nat, nat, state, reward, st.booleans(), st.booleans()),
    feedback(),
    st.builds(Proposal, nat, nat, st.integers(0, LIM.kmax), action, st.floats(0.0, 1.0)),
    st.builds(Command, nat, nat, action),
    st.builds(
        Start,
        nat,
        st.dictionaries(st.text(max_size=10), scalar, max_size=8),
        st.tuples(
            st.integers(1, 2**40), st.integers(1, 2**20), st.one_of(st.none(), st.floats(-MAX_REWARD, MAX_REWARD))
        ),
    ),
    st.builds(Ready, st.sampled_from(["env", "slave"]), st.integers(0, 64)),
    st.builds(EpisodeStart, nat),
    st.builds(End, nat),
    st.builds(Stop, st.text(max_size=100)),
    st.builds(
        lambda parts, lags, d: EnvReport(
            parts - 1, parts, lags, [max(x, -1) for x in lags], [max(x, 0) for x in lags], d
        ),
        st.integers(1, 5),
        ints,
        drops,
    ),
    st.builds(DropReport, st.sampled_from(["env", "slave"]), st.integers(0, 64), drops),
    st.builds(Ack, nat, nat, st.integers(0, LIM.kmax)),
    st.builds(
        lambda items: Answers(tuple(items)),
        st.lists(
            st.one_of(
                st.builds(Proposal, nat, nat, st.integers(0, LIM.kmax), action, st.floats(0.0, 1.0)),
                st.builds(Ack, nat, nat, st.integers(0, LIM.kmax)),
            ),
            max_size=LIM.kmax + 1,
        ),
    ),
    st.builds(
        Replay,
        st.integers(0, LIM.kmax),
        nat,
        st.booleans(),
        st.lists(
            st.builds(
                Feedback,
                nat,
                st.just(0),
                st.just(NO_ACTION),
                st.floats(-1e3, 1e3),
                st.integers(0, LIM.n_states - 1),
                st.booleans(),
                st.booleans(),
            ),
            max_size=5,
        ),
    ),
)


@given(st.integers(0, 1000), bodies)
def test_round_trip_every_kind(run, body):
    assert decode(encode(RID, run, body), RID, LIM) == Message(run, body)


ONE_OF_EACH = [
    Observation(0, 1, 2, -1.0),
    Feedback(0, 1, 2, -1.0, 3),
    Proposal(0, 1, 2, 3, 0.5),
    Command(0, 1, 2),
    Start(1, {"world": "wmaze"}, (14, 4, None)),
    Ready("slave", 3),
    EpisodeStart(2),
    End(10),
    Stop("done"),
    EnvReport(0, 1, [-1, 5], [0, 1], [0, 1], {"stale": 1}),
    DropReport("env", 0, {}),
    Ack(0, 7, 2),
    Replay(2, 0, True, [Feedback(0, 0, NO_ACTION, 0.0, 3), Feedback(0, 1, 1, -1.0, 4)]),
    EnvReplay(0, True, [EpisodeStart(0), Command(0, 0, 1), Command(0, 1, 2)]),
    RouterNote("session of slave-1 closed (zid 5f1e, tls/127.0.0.1:40902)"),
    Answers((Proposal(0, 7, 3, 1, 0.25), Ack(0, 7, 4))),
]


def test_one_of_each_kind_round_trips():
    assert {type(b) for b in ONE_OF_EACH} == set(KINDS)
    for body in ONE_OF_EACH:
        assert decode(encode(RID, 3, body), RID, LIM) == Message(3, body)


@settings(max_examples=300)
@given(st.binary(max_size=200))
def test_random_bytes_never_raise(data):
    got = decode(data, RID, LIM)
    assert isinstance(got, (Drop, Message))


@settings(max_examples=300)
@given(st.lists(st.one_of(scalar, st.binary(max_size=5), st.lists(scalar, max_size=3)), max_size=10))
def test_hostile_msgpack_arrays_never_raise(items):
    for head in ([], [SCHEMA, RID], [SCHEMA, RID, 0, 0], [SCHEMA, RID, 4, 0]):
        got = decode(msgpack.packb(head + items, use_bin_type=True), RID, LIM)
        assert isinstance(got, (Drop, Message))


def _raw(code, *fields, schema=SCHEMA, rid=RID, run=0):
    return msgpack.packb([schema, rid, code, run, *fields], use_bin_type=True)


OBS, FB, PROP, CMD, ANS, ACK = (KINDS.index(c) for c in (Observation, Feedback, Proposal, Command, Answers, Ack))


@pytest.mark.parametrize(
    "data, reason",
    [
        (b"", "malformed"),
        (b"\xc1", "malformed"),
        (msgpack.packb({"a": 1}), "malformed"),
        (_raw(CMD, 0, 1, 2) + b"\x00", "malformed"),
        (_raw(CMD, 0, 1, 2, schema=SCHEMA + 1), "schema"),
        (_raw(CMD, 0, 1, 2, rid="other"), "run-id"),
        (_raw(99, 0, 1, 2), "kind"),
        (_raw(CMD, 0, 1), "malformed"),
        (_raw(CMD, 0, 1, 4), "range"),  # action >= n_actions
        (_raw(CMD, 0, 1, -1), "range"),
        (_raw(CMD, 0, 1, True), "type"),
        (_raw(CMD, 0, 1, 2, run=-1), "range"),
        (_raw(OBS, 0, 1, 40, 0.0, False, False), "range"),  # state >= n_states
        (_raw(OBS, 0, 1, 3, math.inf, False, False), "range"),
        (_raw(OBS, 0, 1, 3, 0.0, 1, False), "type"),
        (_raw(FB, 0, 3, NO_ACTION, 0.0, 1, False, False), "range"),  # NO_ACTION after step 0
        (_raw(FB, 0, 0, 2, 0.0, 1, False, False), "range"),  # an action at step 0
        (_raw(PROP, 0, 1, 16, 2, 0.5), "range"),  # k > kmax
        (_raw(PROP, 0, 1, 3, 2, 1.5), "range"),  # confidence > 1
        (_raw(PROP, 0, 1, 3, 2, math.nan), "range"),
        (_raw(PROP, 0, 1, 3, 2, "high"), "type"),
        (b"\x00" * (MAX_MESSAGE + 1), "malformed"),
        (_raw(ANS, [PROP, 0, 1, 16, 2, 0.5]), "range"),  # an answer's k > kmax
        (_raw(ANS, [PROP, 0, 1, 3, 2]), "malformed"),
        (_raw(ANS, [CMD, 0, 1, 2]), "kind"),  # only a Proposal or an Ack
        (_raw(ANS, [True, 0, 1, 3, 2, 0.5]), "kind"),
        (_raw(ANS, 5), "kind"),
        (_raw(ANS, *([ACK, 0, 1, 2] for _ in range(LIM.kmax + 2))), "malformed"),  # more than the run's slaves
    ],
)
def test_bad_messages_are_dropped_with_their_reason(data, reason):
    got = decode(data, RID, LIM)
    assert isinstance(got, Drop) and got.reason == reason, got


def test_without_limits_only_types_and_signs_are_checked():
    assert decode(encode(RID, 0, Command(0, 1, 99)), RID) == Message(0, Command(0, 1, 99))


def test_answers_bound_holds_the_largest_answers_a_group_can_send():
    """The master refuses an Answers message longer than answers_bound(group size) before
    decoding it: no well-formed message of a group's answers is that long, whatever its
    run id, episode, step, k, action and confidence."""
    run_id, huge = "r" * 64, 2**64 - 1
    for n in (1, 2, 8, 1025):
        props = Answers(tuple(Proposal(huge, huge, 1024, huge, 0.123456789) for _ in range(n)))
        acks = Answers(tuple(Ack(huge, huge, 1024) for _ in range(n)))
        for body in (props, acks):
            assert len(encode(run_id, huge, body)) <= answers_bound(n), (n, type(body.items[0]).__name__)
    assert MAX_ANSWERS == 1025  # a group of every k a slave's name may carry, 0..1024


def test_report_parts_rejoin():
    lags = list(range(-1, 2 * REPORT_PART + 7))
    parts = report_parts(lags, lags, [x + 1 for x in lags], {"stale": 2})
    assert [p.part for p in parts] == [0, 1, 2] and all(p.parts == 3 for p in parts)
    assert [x for p in parts for x in p.lags] == lags
    assert parts[0].drops == {"stale": 2} and parts[1].drops == {}
    assert all(len(encode(RID, 0, p)) < 40_000 for p in parts)


def test_drop_counter_counts_every_drop_and_rate_limits_logs():
    now = [0.0]
    from dsarsa.common.transport import DropCounter

    c = DropCounter(interval=5.0, clock=lambda: now[0])
    assert c.add("stale") is True
    assert c.add("stale") is False
    assert c.add("range") is True
    now[0] = 6.0
    assert c.add("stale") is True
    assert c.counts == {"stale": 3, "range": 1} and c.total == 4


def test_keys_are_under_the_run_namespace():
    k = Keys("abc")
    assert all(key.startswith("dsarsa/abc/") for key in k.data_keys(3))
    assert k.who("dsarsa/abc/alive/slave/7") == ("slave", 7)
    assert k.who("dsarsa/abc/alive/env") == ("env", 0)
    assert k.who("dsarsa/abc/alive/slave/x") is None
    assert k.answers_of(k.answers(2, 9)) == (2, 9) and k.answers(2, 9) == "dsarsa/abc/master/answers/2-9"
    for other in (
        "dsarsa/abc/master/answers/9-2",
        "dsarsa/abc/master/answers/3-3",
        "dsarsa/abc/master/answers/-3",
        "dsarsa/abc/master/answers/1-2/x",
        "dsarsa/xyz/master/answers/1-2",
        "dsarsa/abc/master/answers/01-2",  # one group, one key: the policy matches keys exactly
        "dsarsa/abc/master/answers/\u00b2-3",  # digits, but not ASCII ones
        "dsarsa/abc/master/answers/\u0661-\u0663",
        k.proposal(1),
    ):
        assert k.answers_of(other) is None, other
    for other in ("dsarsa/abc/alive/slave/03", "dsarsa/abc/alive/slave/\u00b2", "env", "dsarsa/abc/alive/slave/3/x"):
        assert k.who(other) is None, other
    with pytest.raises(ValueError):
        Keys("a/b")


def test_link_latency_parse_and_ordered_intake():
    from dsarsa.common.link import DelayedIntake, Latency

    assert Latency.parse("30:5") == Latency(30.0, 5.0) and not Latency.parse(None).active
    for bad in ("x", "5:9", "-1"):
        with pytest.raises(ConfigError):
            Latency.parse(bad)
    intake = DelayedIntake(Latency(30.0, 20.0), np.random.default_rng(0))
    for i in range(50):
        intake.push(i, now=i * 0.001)
    assert 0.010 <= intake.next_release() <= 0.050
    out, t = [], 0.0
    while len(out) < 50:
        t += 0.001
        while (x := intake.pop(t)) is not None:
            out.append(x)
    assert out == list(range(50))  # jitter never reorders
    assert intake.next_release() is None


# -- the step messages' fast path ------------------------------------------------------
edge = st.one_of(
    st.integers(-3, 45),
    st.sampled_from([True, False, None, 2**70, -1]),
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.text(max_size=2),
    st.sampled_from([0.0, 1.0, -0.0, 1.0000001, -1e-300, math.inf, -math.inf, math.nan]),
)


step_bodies = bodies.filter(lambda b: isinstance(b, (Observation, Feedback, Proposal, Command)))


@st.composite
def near_step_messages(draw):
    """A well-formed step message's fields with up to two replaced by edge values."""
    body = draw(step_bodies)
    fields = msgpack.unpackb(encode(RID, 0, body))[4:]
    for _ in range(draw(st.integers(0, 2))):
        fields[draw(st.integers(0, len(fields) - 1))] = draw(edge)
    return KINDS.index(type(body)), fields


@settings(max_examples=1500, deadline=None)
@given(near_step_messages())
def test_fast_step_path_accepts_only_what_the_full_check_accepts(message):
    """_step_body (one exact-type test) never accepts what _body refuses, and gives the
    same message when both accept; everything it declines goes to _body for a reason."""
    from dsarsa.common.wire import _body, _Invalid, _step_body

    code, fields = message
    fast = _step_body(code, list(fields), LIM)
    try:
        slow = _body(code, list(fields), LIM)
    except _Invalid:
        slow = None
    if fast is not None:
        assert slow == fast and type(slow) is type(fast)


@given(step_bodies)
def test_fast_step_path_takes_every_well_formed_step_message(body):
    from dsarsa.common.wire import _step_body

    f = msgpack.unpackb(encode(RID, 0, body))[4:]
    assert _step_body(KINDS.index(type(body)), f, LIM) == body


# -- the control half the env and slaves share (ControlRole) -----------------------------
def _roles():
    import logging

    from dsarsa.envsvc.service import EnvService
    from dsarsa.slave.service import SlaveService

    keys, log = Keys(RID), logging.getLogger("test-control")
    slave_out, env_out = Outbox(RID), Outbox(RID)
    roles = [
        (SlaveService(3, keys, slave_out, log), slave_out, "slave/3", ("slave", 3)),
        (
            EnvService(keys, env_out, NoLink(), 0.0, __import__("dsarsa.common.link").common.link.Latency()),
            env_out,
            "env",
            ("env", 0),
        ),
    ]
    for role, *_ in roles:
        role.drop.log = log  # drop warnings where caplog sees them
    return keys, roles


CLIFF = (10, 3, 10.0)
"""The Spaces of the default cliff, as the master tells them in Start."""


def test_start_builds_once_and_a_resent_start_is_answered_again():
    from dsarsa.common.config import RunConfig

    keys, roles = _roles()
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=5, steps=10).to_dict()
    for role, out, member, (name, k) in roles:
        start = encode(RID, 0, Start(7, cfg, CLIFF))
        role.handle(keys.start, start)
        built = role.learner if name == "slave" else role.env
        role.handle(keys.start, start)  # the master resent it
        assert (role.learner if name == "slave" else role.env) is built  # not rebuilt
        assert [key for key, _ in out.sent] == [keys.ready(member)] * 2
        assert all(m.body == Ready(name, k) for _, m in out.sent)


def test_a_start_with_a_bad_config_is_dropped_as_config_and_nothing_is_built():
    keys, roles = _roles()
    for role, out, _, _ in roles:
        role.handle(keys.start, encode(RID, 0, Start(7, {"world": "cliff", "algo": "nowhere"}, CLIFF)))
        assert role.drop.counts == {"config": 1} and out.sent == []
        assert role.run == -1


@pytest.mark.parametrize("world", ["maze:/dev/zero", "maze:/nonexistent/maze.txt", "maze:/"])
def test_a_start_naming_an_unreadable_maze_is_dropped_without_reading_it(world):
    """A Start's world path comes off the network: a device, a folder or a missing file is
    a "config" drop at the env, never a read of /dev/zero."""
    keys, roles = _roles()
    role, out, _, _ = next(r for r in roles if r[3][0] == "env")
    role.handle(keys.start, encode(RID, 0, Start(7, {"world": world, "algo": "dsarsa-x"}, CLIFF)))
    assert role.drop.counts == {"config": 1} and out.sent == [] and role.run == -1


def test_a_stop_of_run_minus_one_stops_every_role_and_only_stop_and_its_report_may_carry_it():
    """The master's run is -1 until its first run starts; a Stop it sends then (it gave up
    waiting for its roles) is honoured, and every role, itself at run -1, reports its drops
    before exiting. Any other message of run -1 is dropped."""
    keys, roles = _roles()
    stop = encode(RID, -1, Stop("not present after 60 s"))
    assert decode(stop, RID) == Message(-1, Stop("not present after 60 s"))
    for role, out, member, (name, k) in roles:
        assert role.handle(keys.stop, stop) == "stop", name
        assert [(key, m) for key, m in out.sent] == [(keys.report(member), Message(-1, DropReport(name, k, {})))]
    for body in (Stop("x"), DropReport("slave", 3, {}), Start(7, {}, CLIFF), Ready("slave", 3), End(5)):
        run = -2 if isinstance(body, (Stop, DropReport)) else -1
        got = decode(encode(RID, run, body), RID)
        assert isinstance(got, Drop) and got.reason == "range" and f"got {run}" in got.detail, body


@pytest.mark.parametrize(
    "config, spaces, rule, who",
    [
        ({"world": "cliff", "algo": "dsarsa-x", "kmax": 10**12}, CLIFF, "--kmax must be <=", "env slave"),
        ({"world": "cliff", "algo": "dsarsa-x"}, (10**9, 3, 10.0), "model too large", "slave"),
        ({"world": "cliff", "algo": "mbs-rmax", "k": 3}, (10, 3, None), "needs R_max", "slave"),
        ({"world": "cliff", "algo": "dsarsa-k", "k": 3, "prefill": "7"}, CLIFF, "prefill", "env"),
        ({"world": "nowhere", "algo": "dsarsa-x"}, CLIFF, "--world", "env"),
        ({"world": None, "algo": "dsarsa-x"}, CLIFF, "config world must be str", "env slave"),
        ({"world": "cliff", "algo": "dsarsa-x", "h": 10.5}, CLIFF, "config h must be int", "env slave"),
        ({"world": "cliff", "algo": "dsarsa-k", "k": True}, CLIFF, "config k must be int", "env slave"),
        ({"world": "cliff", "algo": "dsarsa-x", "prefill": "\u00b2"}, CLIFF, "--prefill must be", "env slave"),
        ({"world": "maze:a\x00b", "algo": "dsarsa-x"}, CLIFF, "cannot read", "env"),
        (
            {"world": "cliff", "algo": "dsarsa-x", "confidence_window": 2**63},
            CLIFF,
            "--confidence-window must be <=",
            "env slave",
        ),
        ({"world": "cliff", "algo": "mbs-rmax", "k": 5, "rmax_t": 10**12}, CLIFF, "--rmax-t must be <=", "env slave"),
        (
            {"world": "cliff", "algo": "dsarsa-x", "delay": "0," * 500_000 + "0"},
            CLIFF,
            "at most 1000 entries",
            "env slave",
        ),
        ({"world": "cliff", "algo": "dsarsa-x", "delay": "5@0,\u00b2@9"}, CLIFF, "--delay must be K", "env slave"),
    ],
)
def test_a_start_fails_the_checks_of_the_role_it_reaches(config, spaces, rule, who, caplog):
    """Env and slaves check a Start's config before building anything (kmax 10**12 must be
    refused without making a list of 10**12 slaves): both resolve it as the CLI does; the
    env checks the world and the prefill, a slave the model-size rule on the spaces the
    master told it (it never builds a world)."""
    keys, roles = _roles()
    for role, out, _, (name, _) in roles:
        caplog.clear()
        role.handle(keys.start, encode(RID, 0, Start(7, config, spaces)))
        if name in who.split():
            assert role.drop.counts == {"config": 1} and out.sent == [] and role.run == -1
            assert rule in caplog.text
        else:
            assert role.drop.counts == {} and role.run == 0, name


@pytest.mark.parametrize(
    "spaces, reason",
    [
        ([10, 3], "type"),
        ("10,3,1", "type"),
        ([0, 3, 1.0], "range"),
        ([10, 0, None], "range"),
        ([10, 3, float("inf")], "range"),
        ([10, 3, 1e300], "range"),
        ([10.0, 3, None], "type"),
        ([True, 3, None], "type"),
        ([10, 3, "1"], "type"),
    ],
)
def test_a_start_with_bad_spaces_is_dropped(spaces, reason):
    import msgpack

    payload = msgpack.packb([SCHEMA, RID, KINDS.index(Start), 0, 7, {"world": "cliff"}, spaces])
    got = decode(payload, RID)
    assert isinstance(got, Drop) and got.reason == reason, got


def test_a_reward_beyond_the_bound_is_a_range_drop():
    """A forged stream of 1e308 rewards would overflow Q to inf and then nan."""
    for r in (MAX_REWARD * 1.5, -1e308):
        for body in (Feedback(0, 1, 0, r, 2), Observation(0, 1, 2, r)):
            got = decode(encode(RID, 0, body), RID, LIM)
            assert isinstance(got, Drop) and got.reason == "range", (body, got)


def test_kernel_select_on_a_nan_row_picks_what_select_picks():
    """A NaN anywhere in the row (a Q that a forged reward would have spoilt): the kernel's
    select, on a Python list and compiled on a numpy row, picks what Policy.select picks."""
    from dsarsa.slave import kernel
    from dsarsa.slave.bank import POLICY_CODES
    from dsarsa.slave.compiled import load
    from dsarsa.slave.policies import Policy

    fast = load()
    for row in ([np.nan, 1.0, 2.0], [1.0, np.nan, 2.0], [2.0, 1.0, np.nan]):
        q = np.array([row])
        for text in ("greedy", "egreedy:0.1", "softmax:0.5"):
            p = Policy.parse(text)
            code, param = POLICY_CODES[p.kind], float(p.param)
            for u0, u1 in ((0.7, 0.9), (0.99, 0.05)):
                want = int(p.select(q, np.array([[u0, u1]]))[0])
                assert kernel.select(list(row), 0, 3, code, param, u0, u1, [0.0] * 3, 0) == want, (row, text)
                if fast is not None:
                    assert fast.select(q[0], 0, 3, code, param, u0, u1, np.zeros(3), 0) == want, (row, text)


def _master():
    """A master protocol, begun, whose sends and drops are recorded."""
    from pathlib import Path

    from dsarsa.common.config import RunConfig
    from dsarsa.common.transport import DropLog
    from dsarsa.envsvc.build import world_spaces
    from dsarsa.master.options import MasterOptions
    from dsarsa.master.protocol import MasterProtocol

    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=3, steps=10, runs=1).resolve()
    opts = MasterOptions(out=Path("unused.json"), env_timeout=1.0, ready_timeout=5.0, progress_every=10**9)
    proto = MasterProtocol(cfg, world_spaces(cfg), Keys(RID), opts, DropLog(logging.getLogger("test")))
    proto.begin(0.0)
    return proto


def test_the_master_assembles_an_env_report_only_from_consistent_parts():
    from dsarsa.master.context import Abort
    from dsarsa.master.ending import Report

    key = Keys(RID).report("env")
    junk = [
        EnvReport(0, 2, [1], [1], [1]),
        EnvReport(5, 6, [1], [1], [1]),
        EnvReport(1, 3, [1], [1], [1]),
        EnvReport(0, 1, [1, 2], [1], [1]),
    ]
    real = EnvReport(0, 1, [5, 5], [0, 1], [0, 1])
    ctx = _master().ctx
    report = Report(ctx, 2, 0.0)
    for body in junk[1:] + [real]:
        report.on_message(key, body, 0.0)
    assert report.over(0.0) and report.report.lags == [5, 5] and ctx.drop.counts == {"range": 1}  # unequal lists
    ctx = _master().ctx
    report = Report(ctx, 2, 0.0)
    for body in junk:
        report.on_message(key, body, 0.0)
    assert not report.over(0.0)
    report.on_time(0.5)  # not yet: End again at 1 s
    with pytest.raises(Abort, match="no env report within 1 s"):  # never complete: an Abort, not a KeyError
        report.on_time(1.0)


def test_the_master_keeps_drop_reports_only_from_its_roles_on_their_keys():
    keys = Keys(RID)
    proto = _master()
    for key, body in [
        (keys.report("x"), DropReport("slave", 2, {"stale": 1})),
        (keys.report("slave/99"), DropReport("slave", 99, {"stale": 1})),
        (keys.report("slave/2"), DropReport("slave", 2, {"stale": 4})),
    ]:
        proto.receive(key, encode(RID, 5, body), 0.0)
    assert proto.ctx.reports == {"slave2": {"stale": 4}}
    assert proto.ctx.drop.counts == {"range": 2}


def _started(name: str):
    from dsarsa.common.config import RunConfig

    keys, roles = _roles()
    role, out, member, _ = next(r for r in roles if r[3][0] == name)
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=5, steps=10).to_dict()
    role.handle(keys.start, encode(RID, 0, Start(7, cfg, CLIFF)))
    out.sent.clear()
    return keys, role, out


def test_the_env_answers_a_resent_step_again_and_never_applies_it_twice():
    """A resend (the master heard nothing within --resend-ms) gets the cached answer."""
    keys, env, out = _started("env")
    start = encode(RID, 0, EpisodeStart(0))
    env.handle(keys.episode, start)
    env.handle(keys.episode, start)  # resent start
    assert [m.body for _, m in out.sent] == [out.sent[0][1].body] * 2 and env.env.step_index == 0
    out.sent.clear()
    cmd = encode(RID, 0, Command(0, 0, 2))
    env.handle(keys.cmd, cmd)
    before = (env.env.global_step, list(env.command_steps), env.env.state)
    env.handle(keys.cmd, cmd)  # resent command
    assert (env.env.global_step, env.command_steps, env.env.state) == before
    assert len(out.sent) == 2 and out.sent[0][1].body == out.sent[1][1].body
    assert out.sent[1][1].body.step == 1 and env.drop.counts == {}
    env.handle(keys.cmd, encode(RID, 0, Command(0, 0, 0)))  # the same step, another action
    assert env.drop.counts == {"stale": 1} and len(out.sent) == 2 and env.env.global_step == 1


def test_a_slave_answers_a_resent_feedback_with_its_proposal_and_learns_it_once():
    keys, slave, out = _started("slave")
    fb0, fb1 = Feedback(0, 0, NO_ACTION, 0.0, 0), Feedback(0, 1, 2, 1.0, 1)
    slave.handle(keys.feedback, encode(RID, 0, fb0))
    slave.handle(keys.feedback, encode(RID, 0, fb1))
    q, n = slave.learner.Q.copy(), slave.learner._n
    slave.handle(keys.feedback, encode(RID, 0, fb1))  # resent
    assert slave.learner._n == n and (slave.learner.Q == q).all()
    assert [m.body for _, m in out.sent[1:]] == [out.sent[1][1].body] * 2
    slave.handle(keys.feedback, encode(RID, 0, Feedback(0, 1, 0, 1.0, 1)))  # not the same step
    assert slave.drop.counts == {"stale": 1} and len(out.sent) == 3


@pytest.mark.parametrize(
    "entries, reason",
    [
        ([[0, 1]], "malformed"),  # neither [episode] nor [episode, step, action]
        ([[0, 1, 9]], "range"),  # an action the world does not have
        ([[-1]], "range"),
        ("not a list", "malformed"),
        ([[0]] * (REPLAY_PART + 1), "malformed"),
    ],
)
def test_an_env_replay_with_a_bad_entry_is_dropped_with_its_reason(entries, reason):
    data = msgpack.packb([SCHEMA, "r", KINDS.index(EnvReplay), 0, 0, True, entries])
    got = decode(data, "r", Limits(10, 4, 3))
    assert isinstance(got, Drop) and got.reason == reason, got


def test_a_router_note_is_bounded_carries_run_minus_one_and_no_role_but_the_master_takes_it():
    note = RouterNote("session of slave-1 closed (zid 5f1e, tls/127.0.0.1:40902)")
    assert decode(encode(RID, -1, note), RID) == Message(-1, note)
    long = decode(encode(RID, -1, RouterNote("x" * (MAX_NOTE + 1))), RID)
    assert isinstance(long, Drop) and long.reason == "type", long
    keys, roles = _roles()
    for role, out, _, (name, _k) in roles:  # forged onto a role's own keys (anyone may, under --insecure)
        for key in (keys.stop, keys.feedback, keys.cmd):
            role.handle(key, encode(RID, -1, note))
        assert out.sent == [], name
        assert sum(role.drop.counter.counts.values()) == 3, (name, role.drop.counter.counts)
