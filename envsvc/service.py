"""The env role as a Zenoh service around EnvCore (its command line is `dsarsa envsvc`).

Lock-step (default): each Command for the expected step is applied at once and answered
with the next Observation. Real-time (--tick-ms T): once an episode's first command is in,
the world advances every T ms with the newest command received, holding it otherwise; the
service records which command step each applied step used. A command the master sends
again (its awaited observation was lost) is answered with the observation that followed
it, from the episode's last RECENT, since real time never sends an old one on its own.
"""

from __future__ import annotations

import time

from dsarsa.common.config import RunConfig
from dsarsa.common.control import ControlRole
from dsarsa.common.errors import EXIT_WORLD, require
from dsarsa.common.link import MAX_TICK_MS, DelayedIntake, Latency
from dsarsa.common.messages import Command, Observation
from dsarsa.common.protocols import World
from dsarsa.common.seeding import generator
from dsarsa.common.transport import DropLog, Inbox, Link, Outbox, Receiver, declare_token, open_session, role_logger
from dsarsa.common.wire import Drop, End, EnvReplay, EpisodeStart, Keys, Limits, Start, report_parts
from dsarsa.envsvc.build import apply_request, build_env, build_world
from dsarsa.envsvc.core import EnvCore
from dsarsa.envsvc.gymworld import WorldError

log = role_logger("env")

RECENT = 1024
"""Real time: how many of the episode's last observations are kept to be sent again."""


class EnvService(ControlRole):
    role = "env"

    def __init__(self, keys: Keys, out: Outbox, rx: Receiver, tick_ms: float, latency: Latency):
        self.keys, self.out, self.rx, self.log = keys, out, rx, log
        self.tick = tick_ms / 1000.0
        self.latency = latency
        self.drop = DropLog(log)
        self.run = -1
        self.env: EnvCore | None = None
        self.built: tuple[RunConfig, int, World] | None = None  # to start over for a replay
        self.limits: Limits | None = None
        self.command_steps: list[int] = []
        self.applied_steps: list[int] = []
        self.newest: Command | None = None  # real-time: newest command of the episode
        self.next_tick: float | None = None
        self._last_obs: Observation | None = None  # the last answer, sent again to a resend
        self._last_cmd: Command | None = None  # lock-step: the command it answered
        # Real time: the episode's last observations by step, sent again when the master
        # resends the command before one (a lost observation is never sent on its own).
        self._recent: dict[int, Observation] = {}
        self.quiet = False  # replaying: apply, do not answer
        self.replayed = 0  # EnvReplay entries applied

    def on_start(self, run: int, start: Start) -> None:
        cfg = self.start_config(run, start, self.env is not None)
        if cfg is None:
            return
        world = build_world(cfg)  # the world exists, the prefill is one of its actions
        env = build_env(cfg, start.seed, world)  # may refuse the config: nothing changed yet
        self.run, self.env, self.built = run, env, (cfg, start.seed, world)
        self.limits = Limits(world.n_states, world.n_actions, max(cfg.slave_ks))
        self._fresh()
        intake = DelayedIntake(self.latency, generator(start.seed, "link", 0)) if self.latency.active else None
        self.rx.set_link(intake, (self.keys.cmd, self.keys.episode))
        log.info(
            "run %d: seed %d, %s, delay %s%s",
            run,
            start.seed,
            cfg.world,
            cfg.delay,
            f", tick {self.tick * 1000:g} ms" if self.tick else "",
        )
        self.hello()

    def _fresh(self) -> None:
        self.command_steps, self.applied_steps = [], []
        self.newest, self.next_tick, self._last_obs, self._last_cmd = None, None, None, None
        self._recent.clear()
        self.replayed = 0

    def _answer(self, obs: Observation) -> None:
        if not self.quiet:
            self.send(self.keys.obs, obs)

    def on_replay(self, rep: EnvReplay) -> None:
        """The run's requests so far, for an env service that (re)joined mid-run (a new
        process, or one cut off by a router restart): a fresh env applies them in order,
        exactly as it would have live, and answers only the last."""
        if self.tick:  # real time cannot be replayed: time did not stop
            self.drop(Drop("refused", "an env replay in real-time mode"), self.keys.env_replay)
            return
        if rep.first == 0:  # the requests from the run's start: a fresh env takes them
            assert self.built is not None, "handle() passes a replay only once a run is built"
            cfg, seed, world = self.built
            self.env = build_env(cfg, seed, world)
            self._fresh()
        if rep.first != self.replayed:
            self.drop(
                Drop("stale", f"env replay from entry {rep.first}, expected {self.replayed}"), self.keys.env_replay
            )
            return
        self.quiet = True
        try:
            for req in rep.requests:
                (self.on_episode if type(req) is EpisodeStart else self.on_command)(req)
        finally:
            self.quiet = False
        self.replayed += len(rep.requests)
        if rep.last and self._last_obs is not None:
            log.info("rejoined run %d after %d replayed requests", self.run, self.replayed)
            self.send(self.keys.obs, self._last_obs)

    def on_episode(self, ep: EpisodeStart) -> None:
        env = self.env
        assert env is not None, "handle() passes a request only once a run is built"
        if ep.episode == env.episode and env.step_index == 0 and self._last_obs is not None:
            self._answer(self._last_obs)  # a resent start: answer again
            return
        if ep.episode != env.episode + 1:
            self.drop(Drop("stale", f"episode {ep.episode} after {env.episode}"), self.keys.episode)
            return
        self.newest, self.next_tick, self._last_cmd = None, None, None
        self._recent.clear()
        self._last_obs = obs = apply_request(env, ep, self.command_steps, self.applied_steps)
        self._answer(obs)  # Alg. 2 line 5

    def on_command(self, cmd: Command) -> None:
        env = self.env
        assert env is not None, "handle() passes a request only once a run is built"
        if not env.valid_action(cmd.action):  # refused, never applied
            self.drop(Drop("refused", f"action {cmd.action!r}"), self.keys.cmd)
            return
        last = self._last_cmd
        if not self.tick and last is not None and (cmd.episode, cmd.step) == (last.episode, last.step):
            if cmd.action != last.action:  # the same step, another action
                self.drop(
                    Drop("stale", f"command for step {cmd.step} with action {cmd.action}, applied {last.action}"),
                    self.keys.cmd,
                )
            else:  # resent: answer, never apply twice
                assert self._last_obs is not None, "the answer to the last command (or to its episode's start)"
                self._answer(self._last_obs)
            return
        if (
            self.tick
            and cmd.episode == env.episode
            and (self._episode_over() or (self.newest is not None and cmd.step <= self.newest.step))
        ):  # sent again, or first come after the episode's end: the observation that followed it
            again = self._recent.get(cmd.step + 1)
            if again is not None:
                self._answer(again)
                return
        if cmd.episode != env.episode or self._episode_over():
            self.drop(Drop("stale", f"command for episode {cmd.episode} step {cmd.step}"), self.keys.cmd)
            return
        if self.tick:
            if cmd == self.newest:  # resent, and its observation is no longer kept
                return
            if cmd.step > env.step_index or (self.newest is not None and cmd.step <= self.newest.step):
                self.drop(Drop("stale", f"command for step {cmd.step}"), self.keys.cmd)
                return
            self.newest = cmd
            if self.next_tick is None:  # the episode's clock starts
                self.next_tick = time.monotonic()
            return
        if cmd.step != env.step_index:
            self.drop(Drop("stale", f"command for step {cmd.step}, expected {env.step_index}"), self.keys.cmd)
            return
        self._last_cmd = cmd
        self._apply(cmd)  # Alg. 2 line 8

    def _episode_over(self) -> bool:
        return self._last_obs is not None and (self._last_obs.done or self._last_obs.truncated)

    def _apply(self, cmd: Command) -> None:
        assert self.env is not None, "handle() passes a request only once a run is built"
        obs = apply_request(self.env, cmd, self.command_steps, self.applied_steps)
        if self.tick:
            recent = self._recent
            recent[obs.step] = obs
            recent.pop(obs.step - RECENT, None)
        self._last_obs = obs
        self._answer(obs)
        if obs.done or obs.truncated:
            self.next_tick = None

    def on_tick(self, now: float) -> None:
        assert self.newest is not None, "the episode's clock runs from its first command"
        self._apply(self.newest)
        if self.next_tick is not None:
            self.next_tick = max(self.next_tick + self.tick, now)

    def report(self) -> None:
        assert self.env is not None, "handle() asks for the report only once a run is built"
        for part in report_parts(self.env.lags, self.command_steps, self.applied_steps, self.drop.counts):
            self.send(self.keys.report("env"), part)

    def _world(self, step, body) -> str | None:
        """Run a step of the world; 'fail' when the world itself failed (a Gymnasium env's
        reset or step raised): the service says why on one line and exits 1."""
        try:
            step(body)
        except WorldError as exc:
            log.error("the world failed, exiting: %s", exc)
            return "fail"
        return None

    def handle(self, key: str, payload: bytes) -> str | None:
        """One data message; 'stop' when the service should exit."""
        verdict, got = self.admit(key, payload)
        if got is None:
            return verdict
        body = got.body
        if self.env is None or got.run != self.run:
            self.drop(Drop("stale", f"{type(body).__name__} for run {got.run}, at run {self.run}"), key)
        elif key == self.keys.episode and isinstance(body, EpisodeStart):
            return self._world(self.on_episode, body)
        elif key == self.keys.cmd and isinstance(body, Command):
            return self._world(self.on_command, body)
        elif key == self.keys.env_replay and isinstance(body, EnvReplay):
            return self._world(self.on_replay, body)
        elif key == self.keys.end and isinstance(body, End):
            self.report()
        else:
            self.drop(Drop("kind", f"{type(body).__name__} on {key}"), key)
        return None


def serve(run_id: str, link: Link, tick_ms: float, latency: Latency, master_timeout: float) -> int:
    """Serve run `run_id` as its env on `link` until Stop (0), the master's absence for
    `master_timeout` s (1) or the world's failure (EXIT_WORLD)."""
    keys = Keys(run_id)
    require(0 <= tick_ms <= MAX_TICK_MS, f"--tick-ms must be in [0, {MAX_TICK_MS:g}], got {tick_ms}")
    require(master_timeout > 0, f"--master-timeout must be > 0, got {master_timeout}")
    with open_session(link) as session:
        inbox, out = Inbox(session, keys.to_env, keys.wake("env")), Outbox(session)
        inbox.side(keys.to_all)
        inbox.watch(keys.alive_master)
        svc = EnvService(keys, out, Receiver(inbox), tick_ms, latency)
        token = declare_token(session, keys.alive_env)  # once subscribed
        log.info("ready on %s", keys.root)
        master_gone: float | None = time.monotonic()
        try:
            while True:
                times = [
                    t
                    for t in (svc.next_tick, None if master_gone is None else master_gone + master_timeout)
                    if t is not None
                ]
                item = svc.rx.get(min(times) if times else None)
                now = time.monotonic()
                if item is None:
                    if svc.next_tick is not None and now >= svc.next_tick:
                        if svc._world(svc.on_tick, now) == "fail":
                            return EXIT_WORLD
                        continue
                    if master_gone is not None and now >= master_gone + master_timeout:
                        log.error("the master was absent for %.0f s: exiting", master_timeout)
                        return 1
                    continue
                if item.alive is not None:
                    master_gone = None if item.alive else now
                    log.info("master %s", "present" if item.alive else "gone")
                else:
                    verdict = svc.handle(item.key, item.payload)
                    if verdict is not None:
                        return 0 if verdict == "stop" else EXIT_WORLD
        finally:
            token.undeclare()
            inbox.close()
            out.close()
