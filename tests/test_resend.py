"""Lost messages are resent and lose nothing: the master protocol, the env service and the
slaves wired by an in-process bus that loses step messages at random (seeded), on a fake
clock.

The master is the sans-I/O MasterProtocol, driven directly: what it sends is delivered
to the env and slave service objects (EnvService, SlaveService, with only zenoh
replaced), their answers come back to it, and when nothing is queued the clock jumps to
the protocol's deadline, so a resend interval of 250 ms costs no real time.
"""

from __future__ import annotations

import logging
import re
from collections import deque
from pathlib import Path

import numpy as np
import pytest

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import ConfigError
from dsarsa.common.fileio import RESUME_MARK
from dsarsa.common.journal import Header, JournalWriter
from dsarsa.common.journal import read as read_journal
from dsarsa.common.link import Latency
from dsarsa.common.messages import Proposal
from dsarsa.common.transport import DropLog, Received
from dsarsa.common.wire import Answers, Keys, Replay, RouterNote, decode, encode
from dsarsa.deploy.compose import run_once
from dsarsa.envsvc.build import replay_env, world_spaces
from dsarsa.envsvc.service import EnvService
from dsarsa.master.options import MasterOptions
from dsarsa.master.protocol import ROUTER_NOTES, MasterProtocol, Resumed
from dsarsa.master.replay import run_streams
from dsarsa.master.resume import resume as resume_journal
from dsarsa.slave.service import SlaveGroup, SlaveService

RID = "resend-1"
log = logging.getLogger("test-resend")


class Clock:
    def __init__(self):
        self.now = 0.0


class MasterRx:
    """What the bus delivered to the master, in order."""

    def __init__(self):
        self.items: deque[Received] = deque()


class Bus:
    """Delivers each put to the roles subscribed to its key; a step message (command,
    episode start, observation, feedback, proposal) is lost with probability `loss`."""

    def __init__(self, keys: Keys, loss: float, seed: int, lose=None):
        self.keys, self.loss = keys, loss
        self.rng = np.random.default_rng(seed)
        self.lose = lose  # or a predicate (key, n) -> bool
        self.step_keys = {keys.cmd, keys.episode, keys.obs, keys.feedback}
        self.to_master = MasterRx()
        self.env: EnvService | None = None
        self.slaves: list[SlaveService] = []
        self.lost = self.sent = 0

    def _lost(self, key: str) -> bool:
        answers = key.startswith(self.keys.proposal(0)[:-1]) or key.startswith(self.keys.answers(0, 1)[:-3])
        if not (key in self.step_keys or answers):
            return False
        self.sent += 1
        gone = self.lose(key, self.sent) if self.lose else self.rng.random() < self.loss
        self.lost += gone
        return gone

    def outbox(self):
        """A role's outbox: its puts go to the master."""
        bus = self

        class Out:
            def put(self, key: str, payload: bytes) -> None:
                if not bus._lost(key):
                    bus.to_master.items.append(Received(key, payload))

            def close(self):
                pass

        return Out()

    def from_master(self, key: str, payload: bytes) -> None:
        if not self._lost(key):
            self.deliver(key, payload)

    def deliver(self, key: str, payload: bytes) -> None:
        k = self.keys
        if key in (k.cmd, k.episode, k.env_replay, k.start, k.stop, k.end):
            self.env.handle(key, payload)
        if key in (k.feedback, k.start, k.stop, k.end) or key.startswith(k.replay(0)[:-1]):
            for s in self.slaves:
                s.handle(key, payload)


class EnvRx:
    def set_link(self, *args):
        pass


def new_env(bus: Bus) -> EnvService:
    return EnvService(bus.keys, bus.outbox(), EnvRx(), 0.0, Latency())


class Wired:
    """A master protocol on a bus, on a fake clock."""

    def __init__(self, proto: MasterProtocol, bus: Bus, clock: Clock):
        self.proto, self.bus, self.clock = proto, bus, clock

    def drive(self) -> MasterProtocol:
        """Until the batch is over (Stop included)."""
        proto, bus, clock = self.proto, self.bus, self.clock
        items = bus.to_master.items
        while True:
            for key, payload in proto.take():
                bus.from_master(key, payload)
            if proto.done:
                return proto
            if items:
                item = items.popleft()
                if item.alive is None:
                    proto.receive(item.key, item.payload, clock.now)
                else:
                    proto.alive(item.key, item.alive, clock.now)
            else:
                assert proto.deadline is not None, "the master would wait for ever"
                clock.now = max(clock.now, proto.deadline)
                proto.tick(clock.now)

    def run(self):
        """The batch's last run, (output, extra); it must succeed."""
        proto = self.drive()
        assert proto.error is None, proto.error
        return proto.outputs[-1], proto.extras[-1]

    @property
    def resent(self) -> int:
        return self.proto.ctx.resent

    @property
    def events(self) -> list[str]:
        return self.proto.events

    @property
    def drop(self):
        return self.proto.ctx.drop

    @property
    def reports(self) -> dict:
        return self.proto.ctx.reports

    @property
    def journal(self):
        return self.proto.journal

    def fails(self, pattern: str) -> str:
        """The batch must end with an error matching `pattern`."""
        proto = self.drive()
        assert proto.error is not None and re.search(pattern, proto.error), proto.error
        return proto.error


def shell(bus: Bus, clock: Clock):
    """(inbox, outbox, keys sent) for the master shell's drive(): the inbox hands over what
    the bus delivered, else moves the clock to the deadline; the outbox puts on the bus."""
    sent: list[str] = []

    class Out:
        def put(self, key, payload):
            sent.append(key)
            bus.from_master(key, payload)

    class Inbox:
        def get(self, deadline):
            if bus.to_master.items:
                return bus.to_master.items.popleft()
            clock.now = max(clock.now, deadline)
            return None

    return Inbox(), Out(), sent


def options(journal: Path | None = None, **kw) -> MasterOptions:
    base = dict(
        out=journal.with_suffix(".json") if journal else Path("unused.json"),
        step_timeout=2.0,
        env_timeout=10.0,
        ready_timeout=10.0,
        progress_every=10**9,
        resend_ms=250.0,
        on_slave_loss="wait",
        journal=journal,
    )
    base.update(kw)
    return MasterOptions(**base)


def master(cfg: RunConfig, bus: Bus, opts: MasterOptions, writer=None, resumed=None) -> MasterProtocol:
    streams = (lambda run: run_streams(opts.journal, run)) if opts.journal is not None else None
    return MasterProtocol(cfg, world_spaces(cfg), bus.keys, opts, DropLog(log), writer, streams, resumed)


def wire(
    cfg: RunConfig,
    loss: float,
    seed: int = 0,
    lose=None,
    resend_ms: float = 250.0,
    on_slave_loss: str = "wait",
    journal: Path | None = None,
    bus: Bus | None = None,
    resume: bool = False,
    slaves=None,
) -> tuple[Wired, Bus, Clock]:
    """A master, and (unless `bus` is given: the roles that outlived a master) an env
    service and the slaves `slaves` (default: all), on a fresh bus, their tokens present;
    with `resume`, the master resumes `journal`."""
    keys = Keys(RID)
    clock = Clock()
    if bus is None:
        bus = Bus(keys, loss, seed, lose)
        bus.env = new_env(bus)
        bus.slaves = [SlaveService(k, keys, bus.outbox(), log) for k in (slaves or cfg.slave_ks)]
    bus.to_master.items.clear()
    opts = options(journal, resend_ms=resend_ms, on_slave_loss=on_slave_loss, resume=resume)
    resumed = None
    if resume:
        writer, folded, outputs, extras = resume_journal(cfg, opts, RID, replay_env)
        resumed = Resumed(outputs, extras, folded.run, folded.loop, folded.request, folded.parts)
    else:
        writer = None if journal is None else JournalWriter.create(journal, Header(RID, cfg.to_dict(), cfg.seed))
    proto = master(cfg, bus, opts, writer, resumed)
    for who in [keys.alive_env, *(keys.alive_slave(s.k) for s in bus.slaves)]:
        bus.to_master.items.append(Received(who, alive=True))
    proto.begin(clock.now)
    w = Wired(proto, bus, clock)
    w.resumed = resumed
    return w, bus, clock


def standard(record) -> tuple:
    return (record.episode_returns, record.episode_lengths, record.step_rewards, record.predicted_delay)


@pytest.mark.parametrize(
    "world, flags",
    [
        ("cliff", dict(algo="dsarsa-x", kmax=4, delay="2", steps=400)),
        ("wmaze", dict(algo="dsarsa-x", kmax=3, delay="2", episodes=3)),
        ("cliff-noisy", dict(algo="dsarsa-k", delay="3", steps=300)),
    ],
)
@pytest.mark.parametrize("loss", [0.02, 0.2])
def test_a_lossy_bus_costs_time_never_results(world, flags, loss):
    cfg = RunConfig(world=world, runs=1, **flags).resolve()
    svc, bus, clock = wire(cfg, loss, seed=3)
    output, extra = svc.run()
    assert bus.lost > 0
    assert standard(output.record) == standard(run_once(cfg, 0).record)
    assert output.lags == run_once(cfg, 0).lags
    assert svc.resent > 0 and not extra["slave_faults"]
    assert clock.now > 0.25  # it waited for the resends


def grouped(bus: Bus, groups) -> None:
    """The bus's slaves hosted as `groups` (tuples of consecutive ks), each a process."""
    bus.slaves = [SlaveGroup([SlaveService(k, bus.keys, bus.outbox(), log) for k in ks]) for ks in groups]


@pytest.mark.parametrize("loss", [0.0, 0.2])
def test_groups_answer_in_one_message_a_step_and_their_run_equals_run(loss):
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=5, delay="2", steps=300, runs=1).resolve()
    svc, bus, clock = wire(cfg, loss, seed=4)
    grouped(bus, [(0, 1, 2), (3,), (4, 5)])
    seen: list[str] = []
    bus.to_master.items = Seen(bus.to_master.items, seen)
    output, extra = svc.run()
    assert standard(output.record) == standard(run_once(cfg, 0).record)
    assert not extra["slave_faults"] and (bus.lost > 0) == (loss > 0)
    keys = bus.keys
    step_keys = {key for key in seen if "/master/proposal/" in key or "/master/answers/" in key}
    assert step_keys == {keys.answers(0, 2), keys.proposal(3), keys.answers(4, 5)}
    counts = [seen.count(keys.answers(0, 2)), seen.count(keys.proposal(3)), seen.count(keys.answers(4, 5))]
    assert min(counts) > 250
    if loss == 0.0:  # one message a step from each process, nothing dropped
        assert counts[0] == counts[1] == counts[2] and svc.drop.counts == {}


class Seen(deque):
    """The master's inbox, noting the key of each message it hands over."""

    def __init__(self, items, seen: list[str]):
        super().__init__(items)
        self.seen = seen

    def popleft(self):
        item = super().popleft()
        if item.alive is None:
            self.seen.append(item.key)
        return item


def test_a_groups_answers_are_taken_only_for_its_own_slaves_once_each_and_the_run_is_exact():
    """A group's key is the proof of who sent it (the router's policy lets only that group
    put on it): a message on it with an answer for another slave, two answers for one
    slave, more bytes than its slaves' answers take, or on a key that is not a group's as
    answers() writes it, is dropped whole and counted once, however well formed, before
    the group's own slaves answer; and the run is exact."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=3, delay="1", steps=60, runs=1).resolve()
    svc, bus, clock = wire(cfg, 0.0)
    grouped(bus, [(0, 1), (2, 3)])
    keys, out = bus.keys, bus.outbox()
    lies = 0

    class Liar:  # answers each Feedback before the groups do, with the best-looking lies
        def handle(self, key, payload):
            nonlocal lies
            fb = decode(payload, RID).body
            if key != keys.feedback or fb.done or fb.truncated:  # only Feedback asking for proposals
                return
            best = [Proposal(fb.episode, fb.step, k, 0, 1.0) for k in range(4)]
            for where, answers in [
                (keys.answers(0, 1), best[2:]),  # others' slaves, on its own key
                (keys.answers(9, 12), best[2:]),  # a group no slave of the run is in
                (keys.answers_prefix + "00-1", best[:2]),  # not as answers() writes it
                (keys.answers_prefix + "\u00b2-3", best[2:]),  # a digit, but not an ASCII one
                (keys.answers(0, 1), [best[0], best[0]]),  # one slave twice
                (keys.proposal(2), best[2:]),  # a slave's own key
                (keys.answers(0, 1), [Proposal(2**63, 2**63, 2**40, 2**63, 1.0)] * 4),  # more bytes than two take
            ]:
                out.put(where, encode(RID, 0, Answers(tuple(answers))))
            lies += 1

    bus.slaves.insert(0, Liar())
    output, _ = svc.run()
    assert lies > 40
    assert standard(output.record) == standard(run_once(cfg, 0).record)
    assert svc.drop.counts == {"range": 6 * lies, "malformed": lies}, svc.drop.counts


@pytest.mark.parametrize("what", ["cmd", "episode", "obs", "feedback", "proposal"])
def test_each_kind_of_lost_step_message_is_resent(what):
    """Lose the first message of one kind: the step is resent once and the run is exact."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=30, runs=1).resolve()
    keys = Keys(RID)
    target = {
        "cmd": keys.cmd,
        "episode": keys.episode,
        "obs": keys.obs,
        "feedback": keys.feedback,
        "proposal": keys.proposal(1),
    }[what]
    gone: list[int] = []

    def lose(key: str, n: int) -> bool:
        if key == target and not gone:
            gone.append(n)
            return True
        return False

    svc, bus, clock = wire(cfg, 0.0, lose=lose)
    output, extra = svc.run()
    assert bus.lost == 1 and svc.resent == 1
    assert standard(output.record) == standard(run_once(cfg, 0).record)
    assert clock.now == pytest.approx(0.25)


@pytest.mark.parametrize("what", ["none", "cmd", "obs", "feedback", "proposal"])
def test_the_longest_step_of_a_run_is_what_a_lost_step_message_cost_it(what):
    """On the fake clock a step takes no time unless it waits: one lost message mid-run
    makes one step wait a resend_ms, and `longest_step_ms` says so."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=30, runs=1).resolve()
    keys = Keys(RID)
    target = {"cmd": keys.cmd, "obs": keys.obs, "feedback": keys.feedback, "proposal": keys.proposal(1)}.get(what)
    seen: list[int] = []

    def lose(key: str, n: int) -> bool:
        if key == target:
            seen.append(n)
            return len(seen) == 10  # the tenth of its kind, well inside the run
        return False

    svc, bus, clock = wire(cfg, 0.0, lose=lose)
    output, extra = svc.run()
    assert bus.lost == (what != "none")
    assert extra["longest_step_ms"] == pytest.approx(0.0 if what == "none" else 250.0)
    assert standard(output.record) == standard(run_once(cfg, 0).record)


def test_duplicates_of_a_resend_are_not_counted_as_hostile_drops():
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=3, delay="1", steps=200, runs=1).resolve()
    svc, bus, _ = wire(cfg, 0.1, seed=5)
    svc.run()
    assert svc.resent > 0
    assert set(svc.drop.counts) <= {"duplicate"}, svc.drop.counts


def test_an_env_that_never_answers_still_ends_the_run_after_env_timeout():
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=1, delay="1", steps=50, runs=1).resolve()
    svc, bus, clock = wire(cfg, 0.0, lose=lambda key, n: key == Keys(RID).obs and n > 20)
    svc.fails("env service silent for 10 s")
    assert 9.9 <= clock.now - 0.0 and svc.resent >= 39  # every 250 ms for 10 s


def _silent_slave(keys: Keys, k: int, first: int, count: int):
    """Lose `count` proposals of slave k from its `first`: a slave silent for a while."""
    seen = []

    def lose(key: str, n: int) -> bool:
        if key != keys.proposal(k):
            return False
        seen.append(n)
        return first <= len(seen) < first + count

    return lose


def test_under_wait_a_silent_slave_is_waited_for_and_the_run_is_exact():
    cfg = RunConfig(world="cliff-noisy", algo="dsarsa-x", kmax=3, delay="2", steps=300, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, clock = wire(cfg, 0.0, lose=_silent_slave(keys, 2, 100, 30))  # 30 x 250 ms: 7.5 s
    output, extra = svc.run()
    assert bus.lost == 30 and clock.now >= 7.5
    assert standard(output.record) == standard(run_once(cfg, 0).record)
    assert not extra["slave_faults"]
    assert any("slaves [2] silent for 2 s" in e and "waiting" in e for e in svc.events)


def test_under_skip_a_silent_slave_is_left_out_and_demoted():
    cfg = RunConfig(world="cliff-noisy", algo="dsarsa-x", kmax=3, delay="2", steps=300, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, clock = wire(cfg, 0.0, lose=_silent_slave(keys, 2, 100, 30), on_slave_loss="skip")
    output, extra = svc.run()
    faults = extra["slave_faults"]["2"]
    assert faults["missed"] >= 3 and faults["demoted_spans"]
    assert any("slave 2 missed 3 deadlines in a row" in e for e in svc.events)


def test_resend_ms_is_checked():
    with pytest.raises(Exception, match="--resend-ms must be > 0"):
        MasterOptions(out=Path("x.json"), resend_ms=0)
    with pytest.raises(Exception, match="--resend-ms must be > 0"):
        MasterOptions(out=Path("x.json"), resend_ms=float("nan"))
    with pytest.raises(Exception, match="--on-slave-loss must be wait or skip"):
        MasterOptions(out=Path("x.json"), on_slave_loss="pray")


def _learner_state(slave: SlaveService) -> tuple:
    L = slave.learner
    return (
        L.Q.tolist(),
        L.e.tolist(),
        L.counts.tolist(),
        L.ml.tolist(),
        L.hits.tolist(),
        L.tries.tolist(),
        L.confidence.tolist(),
        L.episode,
        L._n,
    )


@pytest.mark.parametrize(
    "world, flags, kill_at, fresh",
    [
        ("cliff-noisy", dict(algo="dsarsa-x", kmax=3, delay="2", steps=600), 250, True),
        ("wmaze", dict(algo="dsarsa-x", kmax=3, delay="2", episodes=4), 40, True),
        ("cliff", dict(algo="dsarsa-x", kmax=3, delay="2", steps=2600), 2500, True),  # past REPLAY_PART
        ("wmaze", dict(algo="dsarsa-x", kmax=3, delay="2", episodes=4), 40, False),  # came back stale
    ],
)
def test_a_restarted_slave_rejoins_from_the_journal_with_its_exact_state(world, flags, kill_at, fresh, tmp_path):
    """Slave 2's process dies at the kill_at-th feedback (its token vanishes) and a new one
    starts (its token appears): under wait the master holds the step, Starts the new slave,
    replays the run's feedback from the journal, and takes it back. The runs equal dsarsa
    run's, and the rejoined slave's Q, traces, model, t and T equal its uninterrupted twin's."""
    cfg = RunConfig(world=world, runs=1, **flags).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0, journal=tmp_path / "j.dsj")
    n_fb = [0]
    original = bus.deliver

    def deliver(key, payload):
        if key == keys.feedback:
            n_fb[0] += 1
            if n_fb[0] == kill_at:  # kill slave 2, start a new one
                bus.to_master.items.append(Received(keys.alive_slave(2), alive=False))
                if fresh:  # (or the old one is back, stale)
                    bus.slaves = [s for s in bus.slaves if s.k != 2]
                    bus.slaves.append(SlaveService(2, keys, bus.outbox(), log))
                bus.to_master.items.append(Received(keys.alive_slave(2), alive=True))
                return  # this feedback reached no one
        original(key, payload)

    bus.deliver = deliver
    output, _ = svc.run()
    assert n_fb[0] > kill_at
    assert standard(output.record) == standard(run_once(cfg, 0).record)
    assert any("slave 2 rejoined: replayed" in e for e in svc.events), svc.events
    twin_svc, twin_bus, _ = wire(cfg, 0.0, journal=tmp_path / "twin.dsj")
    twin_svc.run()
    new = next(s for s in bus.slaves if s.k == 2)
    twin = next(s for s in twin_bus.slaves if s.k == 2)
    assert new.replayed >= kill_at - 1 and (new is twin) is False
    assert _learner_state(new) == _learner_state(twin)


@pytest.mark.parametrize("lost", ["start", "ready"])
def test_a_rejoining_slave_whose_start_or_ready_is_lost_is_started_again(lost, tmp_path):
    """Slave 2 is restarted at the 250th feedback, and the Start sent to it, or its Ready,
    is lost (a router restarted under them): the master sends Start again on its resend
    tick, the slave rejoins within a resend, and the run equals dsarsa run's."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=3, delay="2", steps=600, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, clock = wire(cfg, 0.0, journal=tmp_path / "j.dsj")
    n_fb, dropped, original = [0], [], bus.deliver

    class LosesFirstReady:
        def __init__(self, out):
            self.out = out

        def put(self, key, payload):
            if key == keys.ready("slave/2") and not dropped:
                dropped.append(key)
                return
            self.out.put(key, payload)

        def close(self):
            pass

    def deliver(key, payload):
        if key == keys.start and lost == "start" and n_fb[0] >= 250 and not dropped:
            dropped.append(key)
            return
        if key == keys.feedback:
            n_fb[0] += 1
            if n_fb[0] == 250:
                bus.to_master.items.append(Received(keys.alive_slave(2), alive=False))
                out = bus.outbox() if lost == "start" else LosesFirstReady(bus.outbox())
                bus.slaves = [s for s in bus.slaves if s.k != 2] + [SlaveService(2, keys, out, log)]
                bus.to_master.items.append(Received(keys.alive_slave(2), alive=True))
                return
        original(key, payload)

    bus.deliver = deliver
    output, _ = svc.run()
    assert dropped == [keys.start if lost == "start" else keys.ready("slave/2")]
    assert any("slave 2 rejoined: replayed" in e for e in svc.events), svc.events
    assert clock.now < 2.0  # a resend or a few, not --rejoin-timeout
    assert standard(output.record) == standard(run_once(cfg, 0).record)


def _kill(bus: Bus, keys: Keys, k: int, at: int) -> None:
    """Slave k's process dies at the at-th feedback, never to return."""
    n_fb, original = [0], bus.deliver

    def deliver(key, payload):
        if key == keys.feedback:
            n_fb[0] += 1
            if n_fb[0] == at:
                bus.slaves = [s for s in bus.slaves if s.k != k]
                bus.to_master.items.append(Received(keys.alive_slave(k), alive=False))
        original(key, payload)

    bus.deliver = deliver


def test_without_a_journal_a_lost_slave_is_left_out():
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=100, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0)
    _kill(bus, keys, 1, 30)
    output, extra = svc.run()
    assert extra["participants"][-1][2] == [0, 2]
    assert any("slave 1 lost (token gone); going on with 2 slave(s)" in e for e in svc.events)


def test_a_lost_slave_that_never_returns_holds_the_run_only_for_rejoin_timeout(tmp_path):
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=100, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, clock = wire(cfg, 0.0, journal=tmp_path / "j.dsj")
    _kill(bus, keys, 1, 30)
    output, extra = svc.run()
    assert 60.0 <= clock.now < 62.0
    assert any("slave 1 did not rejoin within 60 s" in e for e in svc.events), svc.events
    assert len(output.record.predicted_delay) == 100 and extra["participants"][-1][2] == [0, 2]


def test_a_slave_started_after_the_run_began_joins_it_from_the_journal(tmp_path):
    """As `dsarsa slave --k K` started by hand mid-run: gone before Start (the run goes on
    without it), its token appears at the 60th feedback, and it is caught up and taken in."""
    cfg = RunConfig(world="cliff-noisy", algo="dsarsa-x", kmax=3, delay="2", steps=300, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0, journal=tmp_path / "j.dsj", slaves=(0, 1, 3))
    rx = bus.to_master
    rx.items.append(Received(keys.alive_slave(2), alive=True))  # present, then gone before Start
    rx.items.append(Received(keys.alive_slave(2), alive=False))
    n_fb, original = [0], bus.deliver

    def deliver(key, payload):
        original(key, payload)
        if key == keys.feedback:
            n_fb[0] += 1
            if n_fb[0] == 60:
                bus.slaves.append(SlaveService(2, keys, bus.outbox(), log))
                rx.items.append(Received(keys.alive_slave(2), alive=True))

    bus.deliver = deliver
    output, extra = svc.run()
    parts = extra["participants"]
    assert parts[0][2] == [0, 1, 3] and parts[-1][2] == [0, 1, 2, 3], parts
    assert any("slave 2 rejoined: replayed 6" in e for e in svc.events), svc.events
    joined, twin = next(s for s in bus.slaves if s.k == 2), SlaveService(2, keys, bus.outbox(), log)
    assert 60 <= joined.replayed <= 62
    ctx = svc.proto.ctx
    twin.handle(keys.start, encode(RID, 0, ctx.start_message(ctx.run_seed)))
    twin.on_replay(
        Replay(2, 0, False, [r.feedback for r in read_journal(tmp_path / "j.dsj") if type(r).__name__ == "Step"])
    )
    assert _learner_state(joined) == _learner_state(twin)  # as if it had been there


def test_under_wait_a_slave_silent_past_slave_timeout_is_taken_out_and_named(tmp_path):
    """A slave that lives but answers nothing (not reading, or stopped): after
    --slave-timeout it is taken out as lost, and the master names it on stdout for dsarsa
    up to restart; without a rejoin within --rejoin-timeout the run goes on without it."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=100, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, clock = wire(cfg, 0.0, lose=_silent_slave(keys, 1, 40, 10**9), journal=tmp_path / "j.dsj")
    output, extra = svc.run()
    assert "restart slave 1" in svc.proto.ctx.events.lines
    assert any("slave 1 silent for 30 s (--slave-timeout): taken out" in e for e in svc.events), svc.events
    assert any("slave 1 did not rejoin within 60 s" in e for e in svc.events)
    assert 90.0 <= clock.now < 95.0 and extra["participants"][-1][2] == [0, 2]


def test_a_restarted_slave_gets_its_own_slave_timeout_before_it_is_taken_out_again(tmp_path):
    """A slave silent past --slave-timeout is taken out and (dsarsa up's part, here by
    hand) restarted; the new process is slow to answer its first step (it loads, it learns
    the replay): more than a resend, less than --slave-timeout. Its silence counts from its
    return, so it is taken out once, not again, and the run is exact."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=100, runs=1).resolve()
    keys = Keys(RID)
    restarted = [False]
    slow = [0]  # proposals of the new slave 1 lost so far

    def lose(key: str, n: int) -> bool:
        if key != keys.proposal(1):
            return False
        if restarted[0]:
            slow[0] += 1
            return slow[0] <= 8  # 8 resends, 2 s of its 30 s --slave-timeout
        return n > 120  # the old process stops answering

    svc, bus, clock = wire(cfg, 0.0, lose=lose, journal=tmp_path / "j.dsj")
    proto = svc.proto
    original_tick = proto.tick

    def tick(now):
        original_tick(now)
        if "restart slave 1" in proto.ctx.events.lines and not restarted[0]:  # dsarsa up's part
            restarted[0] = True
            bus.slaves = [s for s in bus.slaves if s.k != 1] + [SlaveService(1, keys, bus.outbox(), log)]
            bus.to_master.items.append(Received(keys.alive_slave(1), alive=False))
            bus.to_master.items.append(Received(keys.alive_slave(1), alive=True))

    proto.tick = tick
    output, extra = svc.run()
    taken = [e for e in svc.events if "slave 1 silent for" in e and "taken out" in e]
    assert restarted[0] and slow[0] > 8 and len(taken) == 1, svc.events
    assert any("slave 1 rejoined: replayed" in e for e in svc.events), svc.events
    assert standard(output.record) == standard(run_once(cfg, 0).record)


# -- the env service and the master recover too ------------------------------------------------


def _replace_env_at(bus: Bus, keys: Keys, at: int, back: bool = True) -> list:
    """The env service's process dies at the at-th command (its token vanishes, the
    command reaches no one) and a new one starts (its token appears), unless not `back`."""
    n, original, envs = [0], bus.deliver, [bus.env]

    def deliver(key, payload):
        if key == keys.cmd:
            n[0] += 1
            if n[0] == at:
                bus.to_master.items.append(Received(keys.alive_env, alive=False))
                if back:
                    bus.env = new_env(bus)
                    envs.append(bus.env)
                    bus.to_master.items.append(Received(keys.alive_env, alive=True))
                return
        original(key, payload)

    bus.deliver = deliver
    return envs


@pytest.mark.parametrize(
    "world, flags, at",
    [
        ("cliff-noisy", dict(algo="dsarsa-x", kmax=3, delay="3", steps=600), 250),
        ("wmaze", dict(algo="dsarsa-x", kmax=2, delay="2", episodes=4), 40),
        ("cliff", dict(algo="dsarsa-k", delay="2", steps=2600), 2300),  # past REPLAY_PART
    ],
)
def test_a_restarted_env_service_is_rebuilt_from_the_journal_and_the_run_is_exact(world, flags, at, tmp_path):
    """The env service dies mid-run and a new one starts: under wait the master holds the
    step, Starts it and replays the run's requests from the journal; the new env's world
    and delay-line generators, queue and episode are the old one's, so the runs, and the
    env's measured lags, equal dsarsa run's."""
    cfg = RunConfig(world=world, runs=1, **flags).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0, journal=tmp_path / "j.dsj")
    envs = _replace_env_at(bus, keys, at)
    output, extra = svc.run()
    twin = run_once(cfg, 0)
    assert len(envs) == 2 and envs[1].replayed >= at - 1
    assert standard(output.record) == standard(twin.record)
    assert extra["env_lags"] == twin.lags
    assert any("env service rejoined: replayed" in e for e in svc.events), svc.events
    twin_svc, twin_bus, _ = wire(cfg, 0.0, journal=tmp_path / "twin.dsj")  # no fault
    twin_svc.run()
    assert _env_state(envs[1]) == _env_state(twin_bus.env)


def _env_state(svc: EnvService) -> tuple:
    """The env service's state: its world's and delay line's generators, the line's
    queue, the episode and step, and what it measured."""
    e = svc.env
    return (
        e.rng.bit_generator.state,
        e.line.rng.bit_generator.state,
        dict(e.line._pending),
        e.episode,
        e.step_index,
        e.global_step,
        e.state,
        e.lags,
        svc.command_steps,
        svc.applied_steps,
    )


def test_a_lost_env_replay_is_sent_again(tmp_path):
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="2", steps=300, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0, journal=tmp_path / "j.dsj")
    _replace_env_at(bus, keys, 100)
    dropped, original = [0], bus.deliver

    def deliver(key, payload):
        if key == keys.env_replay and dropped[0] == 0:
            dropped[0] += 1  # the first replay is lost
            return
        original(key, payload)

    bus.deliver = deliver
    output, _ = svc.run()
    assert dropped[0] == 1
    assert standard(output.record) == standard(run_once(cfg, 0).record)


def test_an_env_that_never_returns_ends_the_run_after_rejoin_timeout(tmp_path):
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=300, runs=1).resolve()
    svc, bus, clock = wire(cfg, 0.0, journal=tmp_path / "j.dsj")
    _replace_env_at(bus, Keys(RID), 50, back=False)
    svc.fails("env service is gone and did not rejoin within 60 s")
    assert 60 <= clock.now < 75


def test_without_a_journal_a_lost_env_ends_the_run_at_once():
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=300, runs=1).resolve()
    svc, bus, clock = wire(cfg, 0.0)
    _replace_env_at(bus, Keys(RID), 50, back=False)
    svc.fails("liveliness token vanished")
    assert clock.now < 5


class Killed(Exception):
    """The master's process dies here."""


def _kill_master_at(bus: Bus, keys: Keys, at: int) -> None:
    n, original = [0], bus.deliver

    def deliver(key, payload):
        if key == keys.cmd:
            n[0] += 1
            if n[0] == at:
                raise Killed
        original(key, payload)

    bus.deliver = deliver


def _master_killed_at(cfg: RunConfig, journal: Path, at: int) -> Bus:
    """A batch whose master dies at its at-th command, its journal abandoned as a kill
    leaves it: the bus, with the roles that outlived the master, delivering again."""
    svc, bus, _ = wire(cfg, 0.0, journal=journal)
    _kill_master_at(bus, Keys(RID), at)
    with pytest.raises(Killed):
        svc.drive()
    svc.journal.abandon()
    bus.deliver = Bus.deliver.__get__(bus)
    return bus


@pytest.mark.parametrize("survivors, torn", [(True, False), (False, False), (False, True)])
def test_a_killed_master_resumes_from_the_journal_and_the_batch_is_exact(survivors, torn, tmp_path):
    """The master dies at the 700th command of a 2-run batch (run 1, its 100th): a new
    master resumes from the journal (cut back to its last whole record if its tail is
    torn), with the env and slaves that outlived it or (the whole tree killed) new ones.
    Every run, with the env's lags, equals dsarsa run's."""
    cfg = RunConfig(world="cliff-noisy", algo="dsarsa-x", kmax=3, delay="3", steps=600, runs=2).resolve()
    keys = Keys(RID)
    journal = tmp_path / "j.dsj"
    bus = _master_killed_at(cfg, journal, 700)
    if torn:
        with open(journal, "ab") as f:
            f.write(b"\x40\x00\x00\x00garbage")  # a record cut short by the kill
    if not survivors:
        bus.env = new_env(bus)
        bus.slaves = [SlaveService(k, keys, bus.outbox(), log) for k in cfg.slave_ks]
    svc2, _, _ = wire(cfg, 0.0, journal=journal, bus=bus, resume=True)
    resumed = svc2.resumed
    assert len(resumed.outputs) == 1 and resumed.run == 1 and resumed.loop.core.steps == 100
    svc2.run()
    outputs = svc2.proto.outputs
    for run, out in enumerate(outputs):
        twin = run_once(cfg, run)
        assert standard(out.record) == standard(twin.record)
        assert out.lags == twin.lags
    assert resumed.extras[0]["env_lags"] == run_once(cfg, 0).lags
    assert any("resumed from the journal at step 100" in e for e in svc2.events), svc2.events


def test_a_resumed_run_reports_the_steps_per_second_of_the_steps_it_ran(tmp_path):
    """Killed at the 200th command of 300, resumed: the rate counts only the steps the new
    master took (one lost observation makes them take 0.25 s on the fake clock)."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=300, runs=1).resolve()
    keys = Keys(RID)
    journal = tmp_path / "j.dsj"
    bus = _master_killed_at(cfg, journal, 200)
    seen: list[int] = []
    bus.lose = lambda key, n: key == keys.obs and (seen.append(n) or len(seen) == 10)
    svc2, _, clock = wire(cfg, 0.0, journal=journal, bus=bus, resume=True)
    done = svc2.resumed.loop.core.steps
    _, extra = svc2.run()
    assert 0 < done < 300 and clock.now == pytest.approx(0.25)
    assert extra["steps_per_s"] == pytest.approx((300 - done) / 0.25)


def test_resume_refuses_a_journal_of_another_config(tmp_path):
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=100, runs=1).resolve()
    journal = tmp_path / "j.dsj"
    JournalWriter.create(journal, Header(RID, cfg.to_dict(), cfg.seed)).close()
    other = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="2", steps=100, runs=1).resolve()
    with pytest.raises(ConfigError, match="the journal's config is not this run's"):
        resume_journal(other, MasterOptions(out=tmp_path / "x.json", journal=journal, resume=True), RID, replay_env)
    with pytest.raises(ConfigError, match="the journal is of run"):
        resume_journal(cfg, MasterOptions(out=tmp_path / "x.json", journal=journal, resume=True), "other", replay_env)


def test_without_a_journal_the_routers_death_is_named_as_such():
    """Every token vanishes at once, this master's own too: the router is gone, and the
    run's error says so rather than "every slave is gone"."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=300, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0)
    bus.to_master.items.append(Received(keys.alive_master, alive=True))
    n, original = [0], bus.deliver

    def deliver(key, payload):
        if key == keys.feedback:
            n[0] += 1
            if n[0] == 50:
                for who in [keys.alive_master, keys.alive_env, *(keys.alive_slave(k) for k in cfg.slave_ks)]:
                    bus.to_master.items.append(Received(who, alive=False))
                return
        original(key, payload)

    bus.deliver = deliver
    svc.fails("the router is gone")


def test_a_lost_stop_is_sent_again_until_every_role_has_reported():
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=50, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0)
    lost, original = [0], bus.deliver

    def deliver(key, payload):
        if key == keys.stop and lost[0] == 0:
            lost[0] += 1  # the first Stop reaches no one
            return
        original(key, payload)

    bus.deliver = deliver
    svc.run()
    assert lost[0] == 1
    assert set(svc.reports) == {"env", "slave0", "slave1", "slave2"}


def test_stop_waits_for_the_report_of_a_role_whose_token_vanished_before_it_was_read():
    """A role reports on Stop and exits: its token may vanish before its report is read.
    The roles whose reports Stop waits for are those present when it was first sent."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=50, runs=1).resolve()
    keys = Keys(RID)
    svc, bus, _ = wire(cfg, 0.0)
    original = bus.deliver

    def deliver(key, payload):
        if key == keys.stop:  # every token is seen gone before any report
            gone = [keys.alive_env, *(keys.alive_slave(k) for k in cfg.slave_ks)]
            bus.to_master.items.extendleft(Received(who, alive=False) for who in reversed(gone))
        original(key, payload)

    bus.deliver = deliver
    svc.run()
    assert set(svc.reports) == {"env", "slave0", "slave1", "slave2"}


def test_a_fault_of_the_masters_own_code_stops_every_role_and_keeps_the_runs(tmp_path):
    """The shell's drive(): an exception out of the protocol (a bug) is logged, the batch
    ends with an internal error, Stop still goes out, and the finished runs are kept."""
    from dsarsa.master.service import Stdout, drive

    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=50, runs=2).resolve()
    keys = Keys(RID)
    svc, bus, clock = wire(cfg, 0.0)
    proto = svc.proto
    inbox, out, sent = shell(bus, clock)
    receive = proto.receive

    def faulty(key, payload, now):
        if len(proto.outputs) == 1 and key == keys.obs:  # run 1's first observation
            raise RuntimeError("a bug")
        receive(key, payload, now)

    proto.receive = faulty
    drive(proto, inbox, out, lambda: None, Stdout(), lambda: clock.now)
    assert proto.done and proto.error == "internal error: RuntimeError: a bug"
    assert len(proto.outputs) == 1 and keys.stop in sent
    assert set(proto.ctx.reports) == {"env", "slave0", "slave1", "slave2"}


def test_a_results_file_that_cannot_be_written_is_one_line_and_the_batch_ends_with_what_it_gathered(
    tmp_path, monkeypatch, capsys
):
    """A full disk at the results file: the write is refused as one ResultsError naming
    the file and the reason (nothing left behind), a failure after a run ends the batch
    through the protocol (every role stopped), and the master's last line says so, and
    how to resume, with exit status 1."""
    import errno

    from dsarsa.master import service

    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=50, runs=2).resolve()
    svc, bus, clock = wire(cfg, 0.0)
    proto = svc.proto
    out = tmp_path / "a.json"

    from dsarsa.common import fileio

    def full(*args, **kwargs):  # the temporary file is written; its rename finds the disk full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(fileio.os, "replace", full)
    with pytest.raises(service.ResultsError, match=f"cannot write the results to {out} \\(No space left on device\\)"):
        service.write_results(cfg, out, proto)

    inbox, outbox, _ = shell(bus, clock)
    service.drive(
        proto, inbox, outbox, lambda: service.write_results(cfg, out, proto), service.Stdout(), lambda: clock.now
    )
    assert proto.done and len(proto.outputs) == 1  # the first run's results could not be written: no second
    assert proto.error == f"cannot write the results to {out} (No space left on device)"
    assert set(proto.ctx.reports) == {"env", "slave0", "slave1", "slave2"}  # Stop reached every role
    assert list(tmp_path.iterdir()) == []
    status = service.ending(proto, out, tmp_path / "j.dsj", proto.error)
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("dsarsa master:")]
    assert status == 1 and len(err) == 1
    assert "No space left on device" in err[0] and err[0].endswith(
        f"{RESUME_MARK}dsarsa up --resume (the journal {tmp_path / 'j.dsj'} holds the batch)"
    )


def test_a_close_record_that_cannot_be_written_is_an_error_though_the_results_are_whole(tmp_path, capsys):
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=20, runs=1).resolve()
    from dsarsa.master import service

    svc, _, _ = wire(cfg, 0.0)
    svc.run()
    out = tmp_path / "a.json"
    why = f"journal {tmp_path / 'j.dsj'}: cannot write (No space left on device)"
    status = service.ending(svc.proto, out, tmp_path / "j.dsj", None, why)
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("dsarsa master:")]
    assert status == 1 and err == [f"dsarsa master: error: {why}; the batch is done and its results are whole in {out}"]


def _silent_bus(keys: Keys, key: str, first: int, count: float):
    """Lose `count` messages on `key` from its `first`: the bus silent for a while, every
    role's token present."""
    seen = [0]

    def lose(k: str, n: int) -> bool:
        if k != key:
            return False
        seen[0] += 1
        return first <= seen[0] < first + count

    return lose


@pytest.mark.parametrize("what", ["obs", "proposals"])
def test_a_silent_bus_with_every_role_present_is_waited_on_and_a_router_restart_asked(what, tmp_path):
    """Nothing arrives for 15 s (60 resends), every token present: under wait with a journal
    the master waits on, asks dsarsa up to restart the router once every --env-timeout,
    and the run is exact."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=200, runs=1).resolve()
    keys = Keys(RID)
    if what == "obs":
        lose = _silent_bus(keys, keys.obs, 50, 60)
    else:  # every slave's proposals lost: 3 slaves x 60 resends
        silent = [_silent_bus(keys, keys.proposal(k), 50, 60) for k in cfg.slave_ks]
        lose = lambda key, n: any(f(key, n) for f in silent)  # noqa: E731
    svc, bus, clock = wire(cfg, 0.0, lose=lose, journal=tmp_path / "j.dsj")
    output, _ = svc.run()
    assert svc.proto.ctx.events.lines.count("restart router") == 1, svc.proto.ctx.events.lines
    assert any("with every role present: waiting on" in e for e in svc.events), svc.events
    assert standard(output.record) == standard(run_once(cfg, 0).record)
    assert 15.0 <= clock.now < 20.0


@pytest.mark.parametrize("what", ["obs", "proposals"])
def test_a_bus_silent_past_rejoin_timeout_ends_the_run_and_says_so(what, tmp_path):
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=1, delay="1", steps=200, runs=1).resolve()
    keys = Keys(RID)
    keys_lost = {keys.obs} if what == "obs" else {keys.proposal(k) for k in cfg.slave_ks}
    svc, bus, clock = wire(cfg, 0.0, lose=lambda key, n: key in keys_lost and n > 40, journal=tmp_path / "j.dsj")
    svc.fails(r"the bus stayed silent for 6\d s \(--rejoin-timeout 60\) with every role present")
    assert 60.0 <= clock.now < 75.0
    assert svc.proto.ctx.events.lines.count("restart router") == 5  # at 10, 20, .. 50 s; at 60 it ends


def test_without_a_journal_a_silent_slave_set_ends_the_run_after_env_timeout():
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=1, delay="1", steps=200, runs=1).resolve()
    keys = Keys(RID)
    lost = {keys.proposal(k) for k in cfg.slave_ks}
    svc, bus, clock = wire(cfg, 0.0, lose=lambda key, n: key in lost and n > 40)
    svc.fails(r"no proposal for step \d+ of episode 0 within 1\d s")
    assert 10.0 <= clock.now < 15.0 and "restart router" not in svc.proto.ctx.events.lines


def test_a_bus_silent_mid_fan_out_is_taken_for_the_router_not_for_the_slaves_it_did_not_reach(tmp_path):
    """The router stops in mid fan-out: slaves 0 and 1 answered step 50, slave 2 never got
    its Feedback, and from then on nothing at all arrives (not even the answers the others
    repeat from their caches). After --env-timeout the master asks for a router restart
    instead of waiting --slave-timeout for slave 2; once the bus is back the run is exact."""
    cfg = RunConfig(world="cliff", algo="dsarsa-x", kmax=2, delay="1", steps=200, runs=1).resolve()
    keys = Keys(RID)
    wedged = [False]
    svc, bus, clock = wire(cfg, 0.0, journal=tmp_path / "j.dsj")
    deliver, to_master = bus.deliver, bus.to_master.items
    seen = [0]

    def partial(key, payload):
        if key == keys.feedback and not wedged[0]:
            seen[0] += 1
            if seen[0] == 50:  # this Feedback reaches slaves 0 and 1 only; then the bus stops
                for s in bus.slaves[:2]:
                    s.handle(key, payload)
                wedged[0] = True
                wedged.append(clock.now)
                return
        if wedged[0] and clock.now < wedged[1] + 15.0:
            return
        deliver(key, payload)

    class Wedged(deque):
        def append(self, item):
            if not (wedged[0] and len(wedged) > 1 and clock.now < wedged[1] + 15.0 and clock.now > wedged[1]):
                super().append(item)

    bus.deliver = partial
    bus.to_master.items = Wedged(to_master)
    output, _ = svc.run()
    assert "restart router" in svc.proto.ctx.events.lines, svc.events
    assert any("nothing on the bus for 10 s" in e for e in svc.events), svc.events
    assert not any("--slave-timeout" in e for e in svc.events), svc.events
    assert standard(output.record) == standard(run_once(cfg, 0).record)


def test_the_routers_notes_of_closed_sessions_are_events_of_the_run_and_bounded():
    """A RouterNote on the router's key mid-run is an event ("router: ..."), up to
    ROUTER_NOTES a batch; one on another key, or past the bound, is dropped and counted.
    None changes the run."""
    cfg = RunConfig(world="cliff", algo="dsarsa-k", delay="2", steps=200, runs=1).resolve()
    keys = Keys(RID)

    def note(i: int) -> bytes:
        return encode(RID, -1, RouterNote(f"session of slave-1 closed (zid {i})"))

    def lose(key: str, n: int) -> bool:
        if n == 50:  # mid-run
            for i in range(ROUTER_NOTES + 3):
                bus.to_master.items.append(Received(keys.router_note, note(i)))
            bus.to_master.items.append(Received(keys.obs, note(-1)))
        return False

    w, bus, _ = wire(cfg, 0.0, lose=lose)
    out, _ = w.run()
    noted = [e for e in w.events if "router: session of slave-1 closed" in e]
    assert len(noted) == ROUTER_NOTES and noted[0].endswith("(zid 0)"), noted[:2]
    assert w.drop.counts == {"range": 4}, w.drop.counts
    assert standard(out.record) == standard(run_once(cfg, 0).record)
