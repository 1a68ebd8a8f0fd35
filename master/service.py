"""`dsarsa master`: Algorithm 2's master as a Zenoh service around MasterCore.

The loop is master.engine.run_episodes with its three calls turned into messages, so the
same seed gives the same `runs` as `dsarsa run`. The master never waits for ever: a slave
that misses --step-timeout or whose token vanishes is left out of that step (and recorded),
and an env silent for --env-timeout ends the run with every result gathered so far.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections import Counter, deque

import numpy as np

from dsarsa.common.config import RunConfig
from dsarsa.common.errors import require
from dsarsa.common.messages import Observation, Proposal
from dsarsa.common.seeding import generator, run_seed
from dsarsa.common.transport import (DelayedIntake, DropLog, Inbox, Latency, Outbox, Receiver,
                              add_role_arguments, declare_token, open_session, role_logger)
from dsarsa.common.wire import (Drop, DropReport, End, EnvReport, EpisodeStart, Keys, Limits, Ready,
                         Start, Stop, decode, encode)
from dsarsa.deploy.report import write_json
from dsarsa.deploy.runargs import add_run_arguments, check_out_path, config_from_args
from dsarsa.deploy.runcmd import payload
from dsarsa.envsvc.worlds import make_world
from dsarsa.master.core import MasterCore
from dsarsa.master.engine import RunOutput

log = role_logger("master")


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p)
    add_role_arguments(p)
    add_fault_arguments(p)


def add_fault_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("faults and link")
    g.add_argument("--step-timeout", type=float, default=2.0,
                   help="seconds to wait for the slaves' proposals of a step (default %(default)s)")
    g.add_argument("--env-timeout", type=float, default=10.0,
                   help="seconds of env silence after which the run stops (default %(default)s)")
    g.add_argument("--ready-timeout", type=float, default=60.0,
                   help="seconds to wait for env and slaves to be present (default %(default)s)")
    g.add_argument("--link-latency-ms", default=None, metavar="D[:J]",
                   help="hold each message on the master<->env link D ms (± J, seeded)")
    g.add_argument("--progress-every", type=int, default=500,
                   help="print progress every N steps (default %(default)s)")


class Abort(Exception):
    """The run cannot go on; the message says why."""


class MasterService:
    def __init__(self, cfg: RunConfig, keys: Keys, out: Outbox, rx: Receiver, args):
        self.cfg, self.keys, self.out, self.rx = cfg, keys, out, rx
        self.step_timeout, self.env_timeout = args.step_timeout, args.env_timeout
        self.ready_timeout = args.ready_timeout
        self.latency = Latency.parse(args.link_latency_ms)
        self.progress_every = args.progress_every
        self.drop = DropLog(log)
        world = make_world(cfg.world, cfg.slip, cfg.h)
        self.ks = cfg.slave_ks
        self.prop_keys = {k: keys.proposal(k) for k in self.ks}
        self.limits = Limits(world.n_states, world.n_actions, max(self.ks))
        self.present: set[tuple[str, int]] = set()
        self.members: set[int] = set()      # slaves taking part in the current run
        self.run = -1
        self.stopping = False
        self.early: deque[Observation] = deque()
        self.reports: dict[str, dict] = {}
        self.events: list[str] = []
        self.t0 = time.perf_counter()

    # -- messages ------------------------------------------------------------------
    def send(self, key: str, body) -> None:
        self.out.put(key, encode(self.keys.run_id, self.run, body))

    def next_message(self, deadline: float):
        """The next valid message of this run as (key, body), a liveliness change
        handled in place (returns ('alive', None)), or None at the deadline."""
        item = self.rx.get(deadline)
        if item is None:
            return None
        if item.alive is not None:
            self.on_alive(item.key, item.alive)
            return "alive", None
        got = decode(item.payload, self.keys.run_id, self.limits)
        if isinstance(got, Drop):
            self.drop(got, item.key)
            return "drop", None
        if isinstance(got.body, DropReport):
            b = got.body
            member = "env" if b.role == "env" else f"slave/{b.k}"
            if item.key != self.keys.report(member) or (b.role == "slave" and b.k not in self.ks):
                self.drop(Drop("range", f"drop report of {b.role} {b.k} on {item.key}"), item.key)
                return "drop", None
            self.reports[member.replace("/", "")] = b.drops
            return "report", None
        if got.run != self.run:
            self.drop(Drop("stale", f"{type(got.body).__name__} of run {got.run}"), item.key)
            return "drop", None
        return item.key, got.body

    def on_alive(self, key: str, alive: bool) -> None:
        who = self.keys.who(key)
        if who is None or (who[0] == "slave" and who[1] not in self.ks):
            return
        if alive:
            self.present.add(who)
        else:
            self.present.discard(who)
        name = who[0] if who[0] != "slave" else f"slave {who[1]}"
        if who[0] == "slave" and not alive and who[1] in self.members:
            self.members.discard(who[1])
            self.event(f"{name} lost (token gone); going on with {len(self.members)} slave(s)")
        elif self.run >= 0 and who[0] != "master" and not self.stopping:
            self.event(f"{name} {'present' if alive else 'gone'}")

    def event(self, text: str) -> None:
        log.warning("%s", text)
        self.events.append(f"run {self.run} step {self.core.steps if self.run >= 0 else 0}: {text}")

    # -- readiness (liveliness, then the Start/Ready hello) ------------------------------
    def wait_present(self) -> None:
        need = {("env", 0)} | {("slave", k) for k in self.ks}
        deadline = time.monotonic() + self.ready_timeout
        while not need <= self.present:
            if self.next_message(deadline) is None:
                missing = sorted(f"{r}{'' if r == 'env' else ' ' + str(k)}" for r, k in need - self.present)
                raise Abort(f"not present after {self.ready_timeout:g} s: {', '.join(missing)}")
        log.info("env and %d slave(s) present", len(self.ks))

    def start_run(self, run: int, seed: int) -> None:
        self.run = run
        start = Start(seed, self.cfg.to_dict())
        want = {("env", 0)} | {("slave", k) for k in self.ks if ("slave", k) in self.present}
        ready: set[tuple[str, int]] = set()
        deadline = time.monotonic() + self.ready_timeout
        while not want <= ready:
            self.send(self.keys.start, start)
            resend = min(deadline, time.monotonic() + 1.0)
            while not want <= ready:
                got = self.next_message(resend)
                if got is None:
                    break
                key, body = got
                if isinstance(body, Ready):
                    if key != self.keys.ready("env" if body.role == "env" else f"slave/{body.k}"):
                        self.drop(Drop("range", f"Ready from {body.role} {body.k} on {key}"), key)
                    else:
                        ready.add((body.role, body.k if body.role == "slave" else 0))
                want &= self.present | {("env", 0)}
            if time.monotonic() >= deadline:
                break
        if ("env", 0) not in ready:
            raise Abort(f"the env service did not answer Start within {self.ready_timeout:g} s")
        self.members = {k for r, k in ready if r == "slave"}
        if not self.members:
            raise Abort("no slave answered Start")
        missing = sorted(set(self.ks) - self.members)
        if missing:
            self.event(f"slaves {missing} not ready; run {run} goes on without them")

    # -- one run (master.engine.run_episodes, as messages) ---------------------------------
    def wait_obs(self, episode: int, step: int) -> Observation:
        while self.early:
            body = self.early.popleft()
            if (body.episode, body.step) == (episode, step):
                return body
            self.drop(Drop("stale", f"observation {body.episode}/{body.step}, "
                                    f"expected {episode}/{step}"), self.keys.obs)
        deadline = time.monotonic() + self.env_timeout
        while True:
            got = self.next_message(deadline)
            if got is None:
                raise Abort(f"env service silent for {self.env_timeout:g} s "
                            f"(waiting for episode {episode} step {step})")
            key, body = got
            if key == self.keys.obs and isinstance(body, Observation):
                if (body.episode, body.step) == (episode, step):
                    return body
                self.drop(Drop("stale", f"observation {body.episode}/{body.step}, "
                                        f"expected {episode}/{step}"), key)
            elif isinstance(body, Proposal):
                self.drop(Drop("late", f"proposal of slave {body.k} for step {body.step}"), key)

    def collect(self, episode: int, step: int) -> list[Proposal]:
        """Line 7: the proposals of the members for this step, until the deadline."""
        got: dict[int, Proposal] = {}
        deadline = time.monotonic() + self.step_timeout
        members, prop_keys = self.members, self.prop_keys
        # got holds members only, so a full count is the whole set (members may shrink).
        while len(got) < len(members) or not members <= got.keys():
            item = self.next_message(deadline)
            if item is None:
                late = sorted(self.members - got.keys())
                if got:
                    self.event(f"slaves {late} missed the {self.step_timeout:g} s deadline of step {step}")
                    break
                if not self.members:
                    raise Abort("every slave is gone")
                deadline = time.monotonic() + self.step_timeout
                self.event(f"no proposal for step {step} within {self.step_timeout:g} s; waiting on")
                continue
            key, body = item
            if not isinstance(body, Proposal):
                if key == self.keys.obs and isinstance(body, Observation):
                    self.early.append(body)          # real-time mode: the env runs ahead
                continue
            if key != (prop_keys.get(body.k) or self.keys.proposal(body.k)):
                self.drop(Drop("range", f"proposal of slave {body.k} on {key}"), key)
            elif (body.episode, body.step) != (episode, step):
                self.drop(Drop("late", f"proposal of slave {body.k} for {body.episode}/{body.step}"), key)
            elif body.k in got or body.k not in self.members:
                self.drop(Drop("stale", f"duplicate or non-member proposal of slave {body.k}"), key)
            else:
                got[body.k] = body
        if not got:
            raise Abort("every slave is gone")
        return [got[k] for k in sorted(got)]

    def run_episodes(self, core: MasterCore, participants: list, decision: list) -> None:
        cfg = self.cfg
        episode = 0
        exhausted = lambda: cfg.steps is not None and core.steps >= cfg.steps  # noqa: E731
        while (cfg.episodes is None or episode < cfg.episodes) and not exhausted():
            self.send(self.keys.episode, EpisodeStart(episode))
            obs = self.wait_obs(episode, 0)
            while True:
                t_obs = time.perf_counter()
                fb = core.feedback(obs)                                   # Alg. 2 line 9
                self.send(self.keys.feedback, fb)
                if fb.last:
                    break
                proposals = self.collect(fb.episode, fb.step)             # line 7
                ks = [p.k for p in proposals]
                if participants and participants[-1][2] == ks:
                    participants[-1][1] += 1
                else:
                    participants.append([core.steps, 1, ks])
                command = core.decide(fb.episode, fb.step, proposals)     # line 8
                self.send(self.keys.cmd, command)
                decision.append(time.perf_counter() - t_obs)
                if core.steps % self.progress_every == 0:
                    self.progress(core)
                obs = self.wait_obs(episode, fb.step + 1)
            episode += 1

    def progress(self, core: MasterCore) -> None:
        recent = core.record.predicted_delay[-200:]
        est = Counter(recent).most_common(1)[0][0] if recent else -1
        rate = core.steps / max(time.perf_counter() - self.run_t0, 1e-9)
        print(f"run {self.run} step {core.steps} episode {len(core.record.episode_lengths)} "
              f"estimated delay {est} slaves {len(self.members)} {rate:,.0f} steps/s", flush=True)

    def env_report(self, steps: int) -> EnvReport:
        self.send(self.keys.end, End(steps))
        # Parts are grouped by the count they claim, so a stray part cannot spoil the real set.
        groups: dict[int, dict[int, EnvReport]] = {}
        deadline = time.monotonic() + self.env_timeout
        while True:
            got = self.next_message(deadline)
            if got is None:
                raise Abort(f"no env report within {self.env_timeout:g} s")
            key, body = got
            if key == self.keys.report("env") and isinstance(body, EnvReport):
                if not len(body.lags) == len(body.command_steps) == len(body.applied_steps):
                    self.drop(Drop("range", f"env report part {body.part}: lists of unequal length"), key)
                    continue
                parts = groups.setdefault(body.parts, {})
                parts[body.part] = body            # part < parts: decode checked it
                if len(parts) == body.parts:
                    ordered = [parts[i] for i in range(body.parts)]
                    return EnvReport(0, 1, [x for p in ordered for x in p.lags],
                                     [x for p in ordered for x in p.command_steps],
                                     [x for p in ordered for x in p.applied_steps], ordered[0].drops)

    def run_one(self, run: int) -> tuple[RunOutput, dict]:
        seed = run_seed(self.cfg.seed, run)
        self.partial = None
        self.core = core = MasterCore(seed, generator(seed, "master"))
        self.start_run(run, seed)
        self.rx.set_link(DelayedIntake(self.latency, generator(seed, "link", 1))
                         if self.latency.active else None, (self.keys.obs,))
        self.run_t0 = time.perf_counter()
        participants: list = []
        decision: list[float] = []
        self.partial = (core, participants)
        self.run_episodes(core, participants, decision)
        elapsed = time.perf_counter() - self.run_t0
        self.progress(core)
        rep = self.env_report(core.steps)
        experienced = [(a - c) + max(lag, 0) for lag, c, a in
                       zip(rep.lags, rep.command_steps, rep.applied_steps)]
        extra = {"participants": participants, "env_lags": rep.lags,
                 "experienced_delay": experienced, "command_steps": rep.command_steps,
                 "applied_steps": rep.applied_steps, "env_drops": rep.drops,
                 "steps_per_s": core.steps / max(elapsed, 1e-9),
                 "decision_ms": {q: float(np.percentile(decision, int(q[1:]))) * 1000 if decision else None
                                 for q in ("p50", "p99")}}
        return RunOutput(core.record, rep.lags), extra

    def stop(self, reason: str) -> None:
        self.members, self.stopping = set(), True
        self.send(self.keys.stop, Stop(reason))
        want = {"env"} | {f"slave{k}" for r, k in self.present if r == "slave"}
        deadline = time.monotonic() + 2.0
        while not want <= self.reports.keys() and self.next_message(deadline) is not None:
            want &= {"env"} | {f"slave{k}" for r, k in self.present if r == "slave"}


def write_results(cfg: RunConfig, path, outputs, extras, svc: MasterService, error: str | None,
                  partial: dict | None) -> dict:
    data = payload(cfg, outputs + [None] * (cfg.runs - len(outputs)))
    for run, extra in zip(data["runs"], extras):
        run.update(extra)
    data["distributed"] = {
        "run_id": svc.keys.run_id, "slaves": svc.ks, "step_timeout": svc.step_timeout,
        "link_latency_ms": str(svc.latency), "events": svc.events,
        "drops": {"master": svc.drop.counts, **svc.reports}, "error": error}
    if partial is not None:
        data["partial_run"] = partial
    write_json(path, data)
    return data


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    path = check_out_path(args.out)
    require(args.step_timeout > 0, f"--step-timeout must be > 0, got {args.step_timeout}")
    require(args.env_timeout > 0, f"--env-timeout must be > 0, got {args.env_timeout}")
    require(args.progress_every >= 1, f"--progress-every must be >= 1, got {args.progress_every}")
    keys = Keys(args.run_id)
    signal.signal(signal.SIGTERM, _interrupt)
    with open_session(args.mode, args.connect, args.listen) as session:
        inbox, out = Inbox(session, keys.to_master, keys.wake("master")), Outbox(session)
        inbox.watch(keys.alive_any)
        svc = MasterService(cfg, keys, out, Receiver(inbox), args)
        token = declare_token(session, keys.alive_master)
        outputs, extras, error, partial = [], [], None, None
        try:
            svc.wait_present()
            for run in range(cfg.runs):
                output, extra = svc.run_one(run)
                outputs.append(output)
                extras.append(extra)
                write_results(cfg, path, outputs, extras, svc, None, None)
        except (Abort, KeyboardInterrupt) as exc:
            error = str(exc) if isinstance(exc, Abort) else "interrupted (SIGINT/SIGTERM)"
            if getattr(svc, "partial", None) is not None and len(outputs) < cfg.runs \
                    and svc.partial[0].steps > 0:
                core, participants = svc.partial
                partial = {**RunOutput(core.record, []).as_json(cfg), "participants": participants}
        finally:
            svc.stop(error or "done")
            data = write_results(cfg, path, outputs, extras, svc, error, partial)
            token.undeclare()
            inbox.close()
            out.close()
    if error:
        if error.startswith("interrupted"):
            print(f"dsarsa master: interrupted; wrote {len(data['runs'])} finished run(s) and the "
                  f"partial one to {path}", file=sys.stderr)
            return 130
        print(f"dsarsa master: error: {error}; wrote {len(data['runs'])} finished run(s) to {path}",
              file=sys.stderr)
        return 1
    return 0
