"""The end of a run and of the batch: the env's report, and Stop.

- Report: End(steps), sent again every max(1 s, --resend-ms) until the env's report is
  whole; no report part for --env-timeout is a silence (Context.silent). A report may
  come in many parts; parts are grouped by the count they claim, so a stray part cannot
  spoil the real set.
- Stopping: Stop, sent again every max(0.5 s, --resend-ms) while the DropReport of a role
  present when Stop was first sent is missing, for STOP_FOR s (dsarsa up's SIGTERM comes
  after). The roles are taken once, at the first Stop: a role reports and then exits, and
  its token may vanish before its report is read.
"""

from __future__ import annotations

from dsarsa.common.wire import Drop, End, EnvReport, Stop
from dsarsa.master.context import Context

STOP_FOR = 2.0
"""Seconds Stop is sent for while reports are missing."""


class Report:
    def __init__(self, ctx: Context, steps: int, now: float):
        self.ctx, self.steps = ctx, steps
        self.groups: dict[int, dict[int, EnvReport]] = {}
        self.deadline = now + ctx.opts.env_timeout
        self.every = max(1.0, ctx.resend)  # a report may be many parts: resend End slowly
        self.report: EnvReport | None = None
        self._send(now)

    def _send(self, now: float) -> None:
        self.ctx.send(self.ctx.keys.end, End(self.steps))
        self.wake = min(self.deadline, now + self.every)

    def on_message(self, key: str, body, now: float) -> None:
        if key != self.ctx.keys.report("env") or type(body) is not EnvReport:
            return
        if not len(body.lags) == len(body.command_steps) == len(body.applied_steps):
            self.ctx.drop(Drop("range", f"env report part {body.part}: lists of unequal length"), key)
            return
        parts = self.groups.setdefault(body.parts, {})
        parts[body.part] = body  # part < parts: decode checked it
        self.ctx.heard()
        if len(parts) == body.parts:
            ordered = [parts[i] for i in range(body.parts)]
            self.report = EnvReport(
                0,
                1,
                [x for p in ordered for x in p.lags],
                [x for p in ordered for x in p.command_steps],
                [x for p in ordered for x in p.applied_steps],
                ordered[0].drops,
            )

    def on_time(self, now: float) -> None:
        if now < self.wake:
            return
        if now >= self.deadline:
            timeout = self.ctx.opts.env_timeout
            self.ctx.silent(now, now - timeout, f"no env report within {timeout:g} s")
            self.deadline = now + timeout
        self._send(now)

    def over(self, now: float) -> bool:
        return self.report is not None


class Stopping:
    def __init__(self, ctx: Context, reason: str, now: float):
        self.ctx, self.stop = ctx, Stop(reason)
        ctx.roster.members, ctx.stopping = set(), True
        self.want = {"env" if r == "env" else f"slave{k}" for r, k in ctx.roster.present if r in ("env", "slave")}
        self.deadline = now + STOP_FOR
        self.timed_out = False
        self._send(now)

    def _send(self, now: float) -> None:
        self.ctx.send(self.ctx.keys.stop, self.stop)
        self.wake = min(self.deadline, now + max(self.ctx.resend, 0.5))

    def missing(self) -> set[str]:
        return self.want - self.ctx.reports.keys()

    def on_message(self, key: str, body, now: float) -> None:
        pass

    def on_time(self, now: float) -> None:
        if now < self.wake:
            return
        if now >= self.deadline:
            self.timed_out = True
        else:
            self._send(now)

    def over(self, now: float) -> bool:
        return self.timed_out or not self.missing()
