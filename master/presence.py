"""Presence: what the master does when a role's liveliness token appears or vanishes.

A vanished member leaves the run (under wait, with a journal, it is awaited to rejoin);
a role whose token appears mid-run is sent Start, to rejoin from the journal; the env's
loss is waited out under wait with a journal, and ends the run otherwise.
"""

from __future__ import annotations

from dsarsa.master.context import ENV, Context
from dsarsa.master.rejoin import Rejoin


class Presence:
    def __init__(self, ctx: Context, rejoin: Rejoin):
        self.ctx, self.rejoin = ctx, rejoin

    def on_alive(self, key: str, alive: bool, now: float) -> None:
        ctx = self.ctx
        who = ctx.keys.who(key)
        if who is None or (who[0] == "slave" and who[1] not in ctx.prop_keys):
            return
        roster = ctx.roster
        if alive:
            roster.present.add(who)
            roster.saw_self |= who[0] == "master"
        else:
            roster.present.discard(who)
        name = who[0] if who[0] != "slave" else f"slave {who[1]}"
        journal = ctx.opts.journal is not None
        timeout = ctx.opts.rejoin_timeout
        if who == ENV and ctx.in_run and not ctx.stopping and ctx.rejoins:
            if not alive:
                roster.env_lost, roster.env_rejoining = now, False
                ctx.event(f"env service lost (token gone); waiting up to {timeout:g} s for it to rejoin")
            else:  # restarted, or back after a router restart
                if roster.env_lost is None:
                    roster.env_lost = now
                roster.env_rejoining = True
                ctx.send_start()
                ctx.event("env service present mid-run: sent Start, to rejoin from the journal")
        elif who[0] == "slave" and not alive and who[1] in roster.members:
            k = who[1]
            roster.members.discard(k)
            if self.rejoin.demotion is not None:
                self.rejoin.demotion.lost(k)
            if journal and ctx.waits:
                roster.lost[k] = now
                ctx.event(
                    f"{name} lost (token gone); waiting up to {timeout:g} s for it to rejoin (--on-slave-loss wait)"
                )
            else:
                ctx.event(
                    f"{name} lost (token gone); going on with {len(roster.members)} slave(s)"
                    + ("" if not journal else "; it may rejoin")
                )
        elif (
            who[0] == "slave" and alive and ctx.in_run and not ctx.stopping and journal and who[1] not in roster.members
        ):
            roster.rejoining.add(who[1])  # a restarted (or late) slave: Start it
            ctx.send_start()
            ctx.event(f"{name} present mid-run: sent Start, to rejoin from the journal")
        elif ctx.run >= 0 and who[0] != "master" and not ctx.stopping:
            ctx.event(f"{name} {'present' if alive else 'gone'}")
