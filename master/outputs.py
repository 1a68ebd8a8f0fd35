"""What a run produces, as the results file stores it: its record and the env's measured
lags, the participants of each stretch of steps, the delay each command met, and an
unfinished run's partial results. Pure: the results file is written by master.results."""

from __future__ import annotations

from dataclasses import dataclass

from dsarsa.common.config import RunConfig
from dsarsa.master.core import RunRecord


@dataclass
class RunOutput:
    record: RunRecord
    lags: list[int]  # the env's measured delay per step (-1: prefill)

    def as_json(self, cfg: RunConfig) -> dict:
        r = self.record
        out: dict = {"seed": r.seed, "episode_returns": r.episode_returns, "episode_lengths": r.episode_lengths}
        if cfg.steps is not None:
            out["step_rewards"] = r.step_rewards
        if cfg.algo == "dsarsa-x":
            out["predicted_delay"] = r.predicted_delay
        return out


def track(participants: list, step: int, ks: list[int]) -> None:
    """The results' `participants`: [first step, steps, ks] for each stretch of equal ks."""
    if participants and participants[-1][2] == ks:
        participants[-1][1] += 1
    else:
        participants.append([step, 1, ks])


def experienced(lags: list, command_steps: list, applied_steps: list) -> list[int]:
    """The delay each applied command experienced: the steps it waited in the line and
    (real time) between its command step and the step it was applied at."""
    return [(a - c) + max(lag, 0) for lag, c, a in zip(lags, command_steps, applied_steps)]


def partial_run(cfg: RunConfig, core, participants: list) -> dict:
    """An unfinished run's results (`partial_run`): per step, as in a finished run. The
    last decided step's reward may not have come yet; its predicted delay is then left
    out, so that step_rewards and predicted_delay have one entry per step."""
    out = {**RunOutput(core.record, []).as_json(cfg), "participants": participants}
    if "step_rewards" in out and "predicted_delay" in out:
        out["predicted_delay"] = out["predicted_delay"][: len(out["step_rewards"])]
    return out
