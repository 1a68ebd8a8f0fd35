"""Who may do what on a run's bus: zenoh's access-control policy, derived from the run's
keys. The router enforces it; subjects are certificate common names (router, env, master,
slave-K, slaves-LO-HI: common/roles.py), one per process, and anything a rule does not
allow is denied. A group's rules are its slaves' with one change: it puts its slaves'
answers on its own answers key, never on a slave's proposal key.

Flows are the router's view: `ingress` is what a client sends it, `egress` what it sends
a client. Subscribing needs both halves (declare ingress, the data egress); a declared
publisher's puts leave its session only if the matching subscriber's declaration reaches
it (declare_subscriber egress on the folder it publishes into).
"""

from __future__ import annotations

from collections.abc import Sequence

from dsarsa.common.errors import ConfigError, require
from dsarsa.common.roles import slaves_name, slaves_of
from dsarsa.common.wire import Keys


def role_grants(keys: Keys, name: str) -> dict[str, list[str]]:
    """The keys of one role, by its certificate's common name: env, master, slave-K or
    slaves-LO-HI."""
    if name == "env":
        return {
            "put": [keys.obs, keys.ready("env"), keys.report("env")],
            "publish_into": [keys.to_master],
            "subscribe": [keys.to_env, keys.to_all],
            "token": [keys.alive_env],
            "watch": [keys.alive_master],
        }
    if name == "master":
        return {
            "put": [
                keys.cmd,
                keys.episode,
                keys.env_replay,
                keys.feedback,
                keys.replays,
                keys.start,
                keys.end,
                keys.stop,
            ],
            "publish_into": [keys.to_env, keys.to_slaves, keys.to_all],
            "subscribe": [keys.to_master],
            "token": [keys.alive_master],
            "watch": [keys.alive_any],
        }
    ks = slaves_of(name)
    if ks is None:
        raise ConfigError(f"no role is named {name!r} (env, master, slave-K or slaves-LO-HI)")
    # One slave answers on its proposal key; a group answers for all its slaves on its own
    # answers key, and has each slave's Ready and DropReport keys.
    answers = [keys.proposal(ks[0])] if len(ks) == 1 else [keys.answers(ks[0], ks[-1])]
    return {
        "put": answers + [key for k in ks for key in (keys.ready(f"slave/{k}"), keys.report(f"slave/{k}"))],
        "publish_into": [keys.to_master],
        "subscribe": [keys.to_slaves, keys.to_all],
        "token": [keys.alive_slave(k) for k in ks],
        "watch": [keys.alive_master],
    }


def _rules(name: str, g: dict[str, list[str]]) -> list[dict]:
    def rule(what: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
        return {
            "id": f"{name}-{what}",
            "permission": "allow",
            "flows": [flow],
            "messages": messages,
            "key_exprs": key_exprs,
        }

    return [
        rule("put", "ingress", ["put"], g["put"]),
        rule("publish", "egress", ["declare_subscriber"], g["publish_into"]),
        rule("subscribe", "ingress", ["declare_subscriber"], g["subscribe"]),
        rule("receive", "egress", ["put"], g["subscribe"]),
        rule("token", "ingress", ["liveliness_token"], g["token"]),
        rule("watch", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], g["watch"]),
        rule("see", "egress", ["liveliness_token"], g["watch"]),
    ]


def slave_processes(slave_ks: Sequence[int], groups: Sequence[Sequence[int]] = ()) -> list[tuple[int, ...]]:
    """The slave processes of a run, in order of their first k: each of `groups` (consecutive
    ks of `slave_ks`, no k in two) is one, and every other slave is one of its own."""
    taken: set[int] = set()
    for g in groups:
        slaves_name(g)  # consecutive, in range
        require(
            set(g) <= set(slave_ks) and not taken & set(g),
            f"a group must hold slaves of the run, none in two groups, got {list(g)} (slaves {list(slave_ks)})",
        )
        taken |= set(g)
    return sorted([tuple(g) for g in groups] + [(k,) for k in slave_ks if k not in taken])


def access_control(keys: Keys, slave_ks: Sequence[int], groups: Sequence[Sequence[int]] = ()) -> dict:
    """The router's `access_control` section for a run whose slaves are `slave_ks`: a
    subject per process, a slave in one of `groups` under its group's name only."""
    rules, subjects, policies = [], [], []
    for name in ["env", "master", *map(slaves_name, slave_processes(slave_ks, groups))]:
        mine = _rules(name, role_grants(keys, name))
        rules += mine
        subjects.append({"id": name, "cert_common_names": [name]})
        policies.append({"id": name, "subjects": [name], "rules": [r["id"] for r in mine]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


STEP_RATE = 5000.0
"""Hz: the most messages a session may put on one of a role's step keys (a slave's
proposal key, a group's answers key, the env's observation key) at the router. A role
sends at most one on it per step round trip, which is at least 0.5 ms on the bare bus
here (tests/bench), so live traffic never comes 0.2 ms apart (a group's answer to a
rejoining slave's Replay may, and a resend recovers it); a flood is cut to this rate."""

CONTROL_RATE = 50.0
"""Hz: the same for a role's Ready and DropReport keys, each sent once per Start or Stop
(resent at most every --resend-ms)."""


def rate_limits(keys: Keys, slave_ks: Sequence[int], groups: Sequence[Sequence[int]] = ()) -> list[dict]:
    """The router's `downsampling` section: on what a session puts (ingress), each key a
    role sends on is held to STEP_RATE or CONTROL_RATE, one rule a key so that no two keys
    share a budget (a group's answers key is its slaves' one step key). The env's report
    (many parts at once) is not limited."""

    def rule(key: str, freq: float) -> dict:
        return {"key_expr": key, "freq": freq}

    rules = [rule(keys.obs, STEP_RATE), rule(keys.ready("env"), CONTROL_RATE)]
    for k in slave_ks:
        rules += [
            rule(keys.proposal(k), STEP_RATE),
            rule(keys.ready(f"slave/{k}"), CONTROL_RATE),
            rule(keys.report(f"slave/{k}"), CONTROL_RATE),
        ]
    for g in slave_processes(slave_ks, groups):
        if len(g) > 1:
            rules.append(rule(keys.answers(g[0], g[-1]), STEP_RATE))
    return [{"id": "roles", "flows": ["ingress"], "messages": ["put"], "rules": rules}]


def endpoint_host(endpoint: str) -> str:
    """The host of tcp/HOST:PORT or tls/HOST:PORT (brackets of an IPv6 address removed)."""
    rest = endpoint.split("/", 1)[-1].split("#")[0]
    host = rest.rsplit(":", 1)[0]
    return host[1:-1] if host.startswith("[") else host


def check_endpoint(e: str, secure: bool) -> None:
    """An endpoint a role may use: tls/HOST:PORT with credentials, tcp/HOST:PORT without;
    no #options or ?metadata (the link's settings are the role's, not the endpoint's)."""
    require(
        "#" not in e and "?" not in e,
        f"endpoint {e!r}: no #options or ?metadata: the link's settings are the role's, not the endpoint's",
    )
    require(
        not secure or ":" not in endpoint_host(e),
        f"endpoint {e!r}: TLS over an IPv6 literal does not connect with zenoh 1.10; use an IPv4 address or a name",
    )
    require(
        e.startswith("tls/" if secure else "tcp/"),
        f"endpoint {e!r}: with "
        + (
            "--credentials the bus is tls/HOST:PORT (plain tcp/ needs --insecure)"
            if secure
            else "--insecure the bus is tcp/HOST:PORT (tls needs --credentials)"
        ),
    )
