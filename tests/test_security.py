"""Only invited processes on the bus: mutual TLS, the run's CA, and per-role access control.

The unit tests check the credentials and the policy; the `distributed` ones attack a real
secure `dsarsa up` on loopback as an outsider and as a compromised slave would.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import signal
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from dsarsa.common.access import access_control, role_grants
from dsarsa.common.credentials import Authority, Bundle, role_name
from dsarsa.common.errors import ConfigError
from dsarsa.common.roles import parse_slaves, slaves_name, slaves_of
from dsarsa.common.wire import Keys
from dsarsa.deploy.cli import main
from dsarsa.deploy.up import free_endpoint
from tests.conftest import GRACE, HANG_CAP, Output, describe, left_behind, run, stop, tree_bytes, wait_for

ROOT = Path(__file__).resolve().parents[1]
NOW = dt.datetime.now(dt.UTC)


# -- credentials ------------------------------------------------------------------------


def test_a_run_folder_gets_one_ca_and_reuses_it(tmp_path):
    a = Authority.open(tmp_path)
    path = a.bundle("slave-2")
    assert oct((tmp_path / "credentials" / "ca.key").stat().st_mode & 0o777) == "0o600"
    assert oct(path.stat().st_mode & 0o777) == "0o600"
    before = path.read_bytes()
    again = Authority.open(tmp_path)
    assert again.cert == a.cert and again.bundle("slave-2").read_bytes() == before  # reused
    Bundle.load(path).check("slave-2")


def test_a_bundle_is_refused_with_its_reason(tmp_path):
    a = Authority.open(tmp_path / "run")
    other = Authority.open(tmp_path / "other")
    good = a.issue("slave-1")
    cases = {
        "expired at": a.issue("slave-1", not_before=NOW - dt.timedelta(days=10), not_after=NOW - dt.timedelta(days=1)),
        "not valid before": a.issue(
            "slave-1", not_before=NOW + dt.timedelta(days=1), not_after=NOW + dt.timedelta(days=10)
        ),
        "not issued by the bundle's CA": Bundle("slave-1", good.ca, other.issue("slave-1").cert, good.key),
        "the key is not the certificate's": Bundle("slave-1", good.ca, good.cert, a.issue("slave-1").key),
        "this role is 'slave-3'": good,
    }
    for reason, bundle in cases.items():
        with pytest.raises(ConfigError, match=reason):
            bundle.check("slave-3" if reason.startswith("this role") else "slave-1")
    good.check("slave-1")
    router = a.issue("router", ("127.0.0.1",))
    router.check("router", "127.0.0.1")
    with pytest.raises(ConfigError, match="does not name the host '10.0.0.9'"):
        router.check("router", "10.0.0.9")


def test_a_bundle_file_that_is_not_one_is_a_one_line_error(tmp_path):
    for text, reason in (
        ("{", "not a bundle"),
        ("[" * 30000 + "]" * 30000, "not a bundle"),
        ('{"format": "x"}', "not a dsarsa-credentials/1"),
        ('{"format": "dsarsa-credentials/1", "role": 1}', "needs the strings"),
    ):
        p = tmp_path / "b.json"
        p.write_text(text)
        with pytest.raises(ConfigError, match=reason):
            Bundle.load(p)
    with pytest.raises(ConfigError, match="cannot read"):
        Bundle.load(tmp_path / "missing.json")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for odd in (fifo, tmp_path, Path("/dev/zero")):  # never opened, so nothing hangs
        with pytest.raises(ConfigError, match="not a regular file"):
            Bundle.load(odd)


def test_a_planted_or_readable_credentials_folder_is_refused(tmp_path):
    """Another user's folder (or one others can read) could hold a CA that is not ours."""
    folder = tmp_path / "run" / "credentials"
    folder.mkdir(parents=True)
    folder.chmod(0o755)
    with pytest.raises(ConfigError, match="must be ours and mode 0700"):
        Authority.open(tmp_path / "run")
    folder.chmod(0o700)
    Authority.open(tmp_path / "run")


def test_a_private_key_is_never_written_through_a_planted_file(tmp_path):
    loot = tmp_path / "loot"
    loot.write_text("")
    (tmp_path / "b.json.tmp").symlink_to(loot)  # a link planted at a guessable temporary name
    Authority.open(tmp_path / "run").issue("slave-1").save(tmp_path / "b.json")
    assert loot.read_text() == "" and not (tmp_path / "b.json").is_symlink()
    assert oct((tmp_path / "b.json").stat().st_mode & 0o777) == "0o600"


def test_role_names_follow_the_rules():
    assert role_name("slave", 3) == "slave-3" and role_name("env") == "env"
    for role, k, reason in (
        ("slave", None, "--k goes with --role slave"),
        ("env", 2, "--k goes with"),
        ("slave", -1, "--k must be in \\[0, 1024\\]"),
        ("slave", 10**20, "--k must be in"),
        ("spy", None, "--role must be"),
    ):
        with pytest.raises(ConfigError, match=reason):
            role_name(role, k)


def test_a_group_of_slaves_has_one_name_and_its_syntax_is_checked():
    assert role_name("slave", (0, 1, 2)) == "slaves-0-2" and role_name("slave", (4,)) == "slave-4"
    assert parse_slaves("0-7") == tuple(range(8)) and parse_slaves("5") == (5,)
    assert slaves_of("slaves-0-7") == tuple(range(8)) and slaves_of("slave-5") == (5,)
    for name in ("slaves-3-3", "slaves-5-2", "slave-03", "slaves-0-2000", "slaves-0", "env", "slave-"):
        assert slaves_of(name) is None, name
    for text in ("7-3", "3-3", "0,2", "-1", "1-", "0-1025", "x", ""):
        with pytest.raises(ConfigError, match=f"--k must be K or LO-HI .*got '{text}'"):
            parse_slaves(text)
    for ks in ((0, 2), (3, 2), ()):
        with pytest.raises(ConfigError, match="consecutive|at least one"):
            slaves_name(ks)


def test_a_group_bundle_checks_for_its_group_and_for_no_other_role(tmp_path):
    bundle = Authority.open(tmp_path).issue("slaves-0-2")
    bundle.check("slaves-0-2")
    for other in ("slave-0", "slaves-0-3", "slaves-1-2"):
        with pytest.raises(ConfigError, match=f"credentials name 'slaves-0-2', but this role is '{other}'"):
            bundle.check(other)


def test_credentials_issue_writes_a_group_bundle_and_refuses_a_bad_group(tmp_path, capsys):
    Authority.open(tmp_path / "run")
    out = tmp_path / "g.json"
    argv = ["credentials", "issue", "--run", str(tmp_path / "run"), "--role", "slave", "--out", str(out)]
    assert main([*argv, "--k", "4-7"]) == 0
    assert "credentials of 'slaves-4-7'" in capsys.readouterr().out
    Bundle.load(out).check("slaves-4-7")
    assert main([*argv, "--k", "7-4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--k must be K or LO-HI" in err and "got '7-4'" in err, err


# -- the policy ---------------------------------------------------------------------------


def test_the_policy_grants_each_role_exactly_its_own_keys():
    keys = Keys("r1")
    acl = access_control(keys, [0, 1])
    assert acl["default_permission"] == "deny"
    assert [s["cert_common_names"] for s in acl["subjects"]] == [["env"], ["master"], ["slave-0"], ["slave-1"]]
    puts = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["messages"] == ["put"] and r["flows"] == ["ingress"]}
    assert puts["slave-1-put"] == [keys.proposal(1), keys.ready("slave/1"), keys.report("slave/1")]
    assert puts["env-put"] == [keys.obs, keys.ready("env"), keys.report("env")]
    assert set(puts["master-put"]) == {
        keys.cmd,
        keys.episode,
        keys.env_replay,
        keys.feedback,
        keys.replays,
        keys.start,
        keys.end,
        keys.stop,
    }
    assert role_grants(keys, "slave-1")["subscribe"] == [keys.to_slaves, keys.to_all]
    for p in acl["policies"]:  # a policy's rules are its own role's
        assert all(r.startswith(p["id"] + "-") for r in p["rules"]) and p["subjects"] == [p["id"]]


def test_a_groups_grants_are_its_slaves_with_one_answers_key_for_their_proposals_and_it_is_one_subject():
    keys = Keys("r1")
    group = role_grants(keys, "slaves-1-3")
    alone = [role_grants(keys, f"slave-{k}") for k in (1, 2, 3)]
    assert group["token"] == [key for g in alone for key in g["token"]]
    # its slaves' Ready and DropReport keys, and its own answers key in place of their proposal keys
    assert group["put"] == [keys.answers(1, 3)] + [key for g in alone for key in g["put"][1:]]
    assert [g["put"][0] for g in alone] == [keys.proposal(k) for k in (1, 2, 3)]
    for what in ("publish_into", "subscribe", "watch"):
        assert group[what] == alone[0][what], what
    acl = access_control(keys, [0, 1, 2, 3, 4], [(1, 2, 3)])
    assert [s["id"] for s in acl["subjects"]] == ["env", "master", "slave-0", "slaves-1-3", "slave-4"]
    rules = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    assert rules["slaves-1-3-put"] == group["put"] and rules["slaves-1-3-token"] == group["token"]
    assert not any(r.startswith(("slave-1-", "slave-2-", "slave-3-")) for r in rules)  # no subject of their own
    for groups, reason in (([(4, 5)], "slaves of the run"), ([(0, 1), (1, 2)], "none in two groups")):
        with pytest.raises(ConfigError, match=reason):
            access_control(keys, [0, 1, 2, 3, 4], groups)
    with pytest.raises(ConfigError, match="no role is named 'slaves-2-1'"):
        role_grants(keys, "slaves-2-1")


# -- the bus, attacked ----------------------------------------------------------------------

ATTACK = r"""
import json, sys, time, zenoh
from dsarsa.common.wire import Keys, Stop, Start, encode
from dsarsa.common.messages import Command, Proposal
endpoint, run_id, mode = sys.argv[1], sys.argv[2], sys.argv[3]
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
# A process the router must refuse retries until this ends: short for those, long for the one
# with valid credentials, whose handshake must succeed however busy the machine is.
conf.insert_json5("connect/timeout_ms", "60000" if mode == "attack" else "3000")
conf.insert_json5("scouting/multicast/enabled", "false")
if mode != "none":
    b = json.load(open(sys.argv[4]))
    import base64
    enc = lambda s: json.dumps(base64.b64encode(s.encode()).decode())
    conf.insert_json5("transport/link/tls/root_ca_certificate_base64", enc(b["ca"]))
    conf.insert_json5("transport/link/tls/connect_certificate_base64", enc(b["cert"]))
    conf.insert_json5("transport/link/tls/connect_private_key_base64", enc(b["key"]))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
try:
    s = zenoh.open(conf)
except zenoh.ZError as exc:
    print("refused:", exc, flush=True)
    sys.exit(0)
keys = Keys(run_id)
seen = []
sub = s.declare_subscriber("**", lambda sample: seen.append(str(sample.key_expr)),
                           allowed_origin=zenoh.Locality.REMOTE)   # not its own puts
alive = s.liveliness().declare_subscriber("**", lambda sample: seen.append(str(sample.key_expr)))
print("connected", flush=True)
end = time.monotonic() + float(sys.argv[5])
n = 0
while time.monotonic() < end:
    if mode == "attack":     # speak for slave 3, command the env, reconfigure and stop the run
        s.put(keys.proposal(3), encode(run_id, 0, Proposal(0, n, 3, 2, 1.0)))
        s.put(keys.cmd, encode(run_id, 0, Command(0, n, 0)))
        s.put(keys.start, encode(run_id, 0, Start(0, {"world": "cliff", "kmax": 9}, (10, 3, 10.0))))
        s.put(keys.stop, encode(run_id, 0, Stop("forged")))
        n += 1
    time.sleep(0.005)
print("seen", len(seen), sorted(set(seen))[:5], "sent", n, flush=True)
s.close()
"""


def attack(endpoint: str, run_id: str, mode: str, bundle: Path | None = None, seconds: float = 3.0) -> str:
    argv = [sys.executable, "-c", ATTACK, endpoint, run_id, mode, str(bundle or ""), str(seconds)]
    proc = run(argv, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


class SecureUp:
    """A secure `dsarsa up` with a long enough run to attack; stopped and checked on close.
    Its waits give up when neither its output nor its files have grown for a stall."""

    def __init__(self, tmp: Path, *flags: str):
        self.out = tmp / "out.json"
        self.run_dir = tmp / "out.run"
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "dsarsa.deploy.cli", "up", *flags, "--out", str(self.out)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.output = Output(self.proc.stdout)
        self.lines = self.output.lines
        first = wait_for(
            lambda: self.lines[:1] or self.output.done,
            self.progress,
            what="`dsarsa up` to start",
            dump=self.output.text,
        )[0]
        assert first.startswith("dsarsa up: run "), first
        self.run_id = first.split()[3].rstrip(",")
        self.endpoint = first.split("router ")[1].split(",")[0]

    def progress(self) -> tuple[int, int]:
        return self.output.chars, tree_bytes(self.run_dir, self.out)

    def finish(self) -> tuple[int, dict]:
        wait_for(
            lambda: self.proc.poll() is not None and self.output.done,
            self.progress,
            what="`dsarsa up` to end",
            dump=self.output.text,
        )
        return self.proc.returncode, json.loads(self.out.read_text())

    def close(self) -> None:
        if self.proc.poll() is None:
            stop(self.proc, grace=60.0)  # up SIGKILLs its roles 2 x 5 s after its SIGTERM
        path = self.run_dir / "pids.json"
        left = left_behind(json.loads(path.read_text()) if path.exists() else {})
        for p in left.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p, signal.SIGKILL)
        assert not left, f"processes left behind after {GRACE:g} s: {describe(left)}\n{self.output.text()}"


@pytest.fixture
def secure(tmp_path):
    started = []

    def start(*flags: str) -> SecureUp:
        started.append(SecureUp(tmp_path, *flags))
        return started[-1]

    yield start
    for u in started:
        u.close()


RUN = ("--world", "cliff", "--kmax", "3", "--steps", "9000", "--runs", "1", "--seed", "4")


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)  # its waits give up on a stall (tests/conftest.py); this is for a hang elsewhere
def test_outsiders_are_refused_and_a_slave_cannot_speak_for_another(secure, tmp_path):
    u = secure(*RUN)
    # A valid slave-1 certificate: it connects, but subscribing to ** shows it nothing,
    # and its forged proposals as slave 3, commands, Start and Stop are denied by the router.
    bundle = u.run_dir / "credentials" / "slave-1.json"
    foreign = tmp_path / "foreign.json"
    Authority.open(tmp_path / "elsewhere").issue("slave-1").save(foreign)
    with ThreadPoolExecutor(4) as pool:  # the four attackers at once, while the run goes on
        inside = pool.submit(attack, u.endpoint, u.run_id, "attack", bundle, seconds=4.0)
        # No certificate: the TLS handshake fails (and plain TCP to the TLS port too).
        bare = pool.submit(attack, u.endpoint, u.run_id, "none")
        plain = pool.submit(attack, u.endpoint.replace("tls/", "tcp/"), u.run_id, "none")
        # A certificate with the right name from another CA: refused.
        other = pool.submit(attack, u.endpoint, u.run_id, "cert", foreign)
        out = inside.result()
        assert "connected" in out and "seen 0 []" in out, out
        for refused in (bare, plain, other):
            assert "refused" in refused.result()
    assert u.proc.poll() is None, "the run ended before the attacks did: lengthen RUN"
    rc, data = u.finish()
    assert rc == 0, "".join(u.lines)
    assert data["distributed"]["error"] is None
    drops = data["distributed"]["drops"]
    assert all(not d for d in drops.values()), drops  # nothing forged even reached a role
    ref = tmp_path / "ref.json"
    assert main(["run", *RUN, "--out", str(ref)]) == 0
    ours, theirs = data["runs"][0], json.loads(ref.read_text())["runs"][0]
    assert all(ours[k] == theirs[k] for k in theirs)


# A probe's zenoh client session on mutual TLS with a bundle's certificate, as a role's:
# the prelude of the probe scripts below.
TLS_CLIENT = r"""
import base64, json, sys, time, zenoh

def session(endpoint, path):
    b = json.load(open(path))
    enc = lambda s: json.dumps(base64.b64encode(s.encode()).decode())
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "60000")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls/root_ca_certificate_base64", enc(b["ca"]))
    conf.insert_json5("transport/link/tls/connect_certificate_base64", enc(b["cert"]))
    conf.insert_json5("transport/link/tls/connect_private_key_base64", enc(b["key"]))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
    return zenoh.open(conf)
"""

GROUP_LIAR = r"""
from dsarsa.common.messages import Feedback, Proposal
from dsarsa.common.wire import Answers, Keys, decode, encode
endpoint, run_id, bundle, seconds = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
keys, lies = Keys(run_id), [0]
s = session(endpoint, bundle)

def answer(sample):  # each Feedback asking for proposals: the best-looking answer of slaves 2 and 3
    got = decode(sample.payload.to_bytes(), run_id)
    fb = getattr(got, "body", None)
    if type(fb) is not Feedback or fb.done or fb.truncated:
        return
    lie = Answers(tuple(Proposal(fb.episode, fb.step, k, 0, 1.0) for k in (2, 3)))
    s.put(keys.answers(0, 1), encode(run_id, got.run, lie))  # its own key, for others' slaves
    s.put(keys.answers(2, 3), encode(run_id, got.run, lie))  # the other group's key
    s.put(keys.proposal(2), encode(run_id, got.run, lie.items[0]))  # a slave's own key
    lies[0] += 1

sub = s.declare_subscriber(keys.feedback, answer)
time.sleep(seconds)
sub.undeclare()
print("lies", lies[0], flush=True)
s.close()
"""


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_a_stolen_group_bundle_cannot_answer_for_slaves_outside_its_group(secure, tmp_path):
    """slaves-0-1's bundle, stolen, answers every Feedback for slaves 2 and 3 with their
    best-looking proposal, on its own answers key, the other group's and slave 2's: the
    router refuses the last two, the master drops each message of the first whole as a
    range drop, and the run is `dsarsa run`'s."""
    u = secure(*RUN, "--slaves-per-process", "2")
    bundle = u.run_dir / "credentials" / "slaves-0-1.json"
    proc = run([sys.executable, "-c", TLS_CLIENT + GROUP_LIAR, u.endpoint, u.run_id, str(bundle), "4"], cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    lies = int(proc.stdout.split()[-1])
    assert lies > 100, proc.stdout
    assert u.proc.poll() is None, "the run ended before the attack did: lengthen RUN"
    rc, data = u.finish()
    assert rc == 0, "".join(u.lines)
    drops = data["distributed"]["drops"]
    # each lie on its own key dropped whole, once; the router let nothing else through
    assert set(drops["master"]) == {"range"} and 0 < drops["master"]["range"] <= lies, drops
    assert all(not d for role, d in drops.items() if role != "master"), drops
    ref = tmp_path / "ref.json"
    assert main(["run", *RUN, "--out", str(ref)]) == 0
    ours, theirs = data["runs"][0], json.loads(ref.read_text())["runs"][0]
    assert all(ours[k] == theirs[k] for k in theirs)


@pytest.mark.distributed
def test_an_expired_or_not_yet_valid_certificate_is_a_clear_one_line_error(tmp_path):
    a = Authority.open(tmp_path)
    for name, window in (("expired", (-10, -1)), ("future", (1, 10))):
        path = tmp_path / f"{name}.json"
        a.issue(
            "slave-1", not_before=NOW + dt.timedelta(days=window[0]), not_after=NOW + dt.timedelta(days=window[1])
        ).save(path)
        proc = run(
            [
                sys.executable,
                "-m",
                "dsarsa.deploy.cli",
                "slave",
                "--k",
                "1",
                "--run-id",
                "r",
                "--connect",
                "tls/127.0.0.1:9",
                "--credentials",
                str(path),
            ],
            cwd=ROOT,
        )
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
        assert ("expired at" if name == "expired" else "not valid before") in proc.stderr, proc.stderr


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["slave", "--k", "1", "--run-id", "r", "--connect", "tcp/127.0.0.1:9"], "needs --credentials BUNDLE or"),
        (
            ["slave", "--k", "1", "--run-id", "r", "--connect", "tls/127.0.0.1:9", "--insecure"],
            "--insecure the bus is tcp/HOST:PORT",
        ),
        (["router", "--listen", "tls/127.0.0.1:9", "--insecure", "--acl", "x.json"], "--acl needs TLS"),
        (["up", "--world", "cliff", "--steps", "5", "--listen", "tcp/127.0.0.1:9"], "plain tcp/ needs --insecure"),
        (
            ["credentials", "issue", "--run", "nowhere", "--role", "slave", "--k", "1", "--out", "b.json"],
            "holds no credentials",
        ),
        (
            ["slave", "--k", "1", "--run-id", "r", "--connect", "tcp/127.0.0.1:9#x=1", "--insecure"],
            "no #options or ?metadata",
        ),
        (["up", "--world", "cliff", "--steps", "5", "--listen", "tls/[::1]:9"], "IPv6 literal"),
        (["up", "--world", "cliff", "--steps", "5", "--listen", "tls/0.0.0.0:9"], "not a wildcard"),
    ],
)
def test_insecure_use_must_be_asked_for_and_is_checked(argv, fragment, tmp_path, capsys):
    rc = main([*argv, *(["--out", str(tmp_path / "o.json")] if argv[0] == "up" else [])])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and fragment in err, err
    assert not (tmp_path / "o.run").exists()


def test_the_router_refuses_a_policy_that_would_not_enforce(tmp_path):
    from dsarsa.deploy.router import load_policy

    for doc in (
        {"default_permission": "deny"},
        {"enabled": False, "default_permission": "deny"},
        {"enabled": True, "default_permission": "allow", "subjects": [{}]},
    ):
        p = tmp_path / "acl.json"
        p.write_text(json.dumps(doc))
        with pytest.raises(ConfigError, match="enabled true, default_permission deny"):
            load_policy(str(p))
    assert load_policy_ok(tmp_path)


def load_policy_ok(tmp_path) -> bool:
    from dsarsa.deploy.router import load_policy

    p = tmp_path / "good.json"
    p.write_text(json.dumps(access_control(Keys("r"), [0])))
    return load_policy(str(p))["enabled"] is True


def test_credentials_issue_never_replaces_a_device_or_fifo(tmp_path, capsys):
    Authority.open(tmp_path / "run")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    rc = main(
        ["credentials", "issue", "--run", str(tmp_path / "run"), "--role", "slave", "--k", "1", "--out", str(fifo)]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "exists and is not a regular file" in err and fifo.exists()


@pytest.mark.distributed
def test_insecure_says_so_on_its_first_line(tmp_path):
    proc = run(
        [
            sys.executable,
            "-m",
            "dsarsa.deploy.cli",
            "up",
            "--insecure",
            "--world",
            "cliff",
            "--kmax",
            "1",
            "--steps",
            "50",
            "--runs",
            "1",
            "--out",
            str(tmp_path / "o.json"),
        ],
        cwd=ROOT,
        watch=[tmp_path],
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    first = proc.stdout.splitlines()[0]
    assert first.startswith("dsarsa up: INSECURE"), first
    assert not (tmp_path / "o.run" / "credentials").exists()


GROUP_PROBE = r"""
from dsarsa.common.wire import Keys
endpoint, run_id, master, group = sys.argv[1:5]
ks = [int(k) for k in sys.argv[5].split(",")]

keys = Keys(run_id)
seen = set()
watch = session(endpoint, master)  # the master's certificate: it receives master/** and sees alive/**
note = lambda sample: seen.add(str(sample.key_expr))
sub = watch.declare_subscriber(keys.to_master, note)
alive = watch.liveliness().declare_subscriber(keys.alive_any, note, history=True)
g = session(endpoint, group)
tokens = [g.liveliness().declare_token(keys.alive_slave(k)) for k in ks]
own = {keys.alive_slave(0), keys.answers(ks[0], ks[-2])}
end, after = time.monotonic() + 60, None
while time.monotonic() < end and (after is None or time.monotonic() < after):
    for key in [keys.answers(ks[0], ks[-2]), keys.answers(ks[0], ks[-1]), *map(keys.proposal, ks)]:
        g.put(key, b"")
    if after is None and own <= seen:
        after = time.monotonic() + 1.5  # as long again for what the router must refuse
    time.sleep(0.02)
print(json.dumps(sorted(seen)), flush=True)
g.close()
watch.close()
"""


@pytest.fixture
def router(tmp_path):
    """A secure router of run r1 whose slaves are 0..3, slaves 0-2 one group: (endpoint,
    the credentials folder). Stopped at teardown."""
    keys, authority = Keys("r1"), Authority.open(tmp_path / "run")
    acl = authority.folder / "acl.json"
    acl.write_text(json.dumps(access_control(keys, [0, 1, 2, 3], [(0, 1, 2)])))
    endpoint = free_endpoint("tls")
    bundle = authority.bundle("router", ("127.0.0.1",))
    argv = ["router", "--listen", endpoint, "--credentials", str(bundle), "--acl", str(acl)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "dsarsa.deploy.cli", *argv],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    out = Output(proc.stdout)
    try:
        wait_for(
            lambda: any(line.startswith("ready") for line in out.lines) or out.done,
            lambda: out.chars,
            what="the router to listen",
            dump=out.text,
        )
        assert not out.done, out.text()
        yield endpoint, authority
    finally:
        stop(proc)


@pytest.mark.distributed
@pytest.mark.timeout(HANG_CAP)
def test_a_group_certificate_speaks_for_its_slaves_and_for_no_other(router):
    """slaves-0-2 puts answers for slaves 0-2 and 0-3, puts proposals as slaves 0..3 and
    declares their tokens: the master sees the group's own answers key and its slaves'
    tokens, and nothing else, which the router refuses."""
    endpoint, authority = router
    master, group = authority.bundle("master"), authority.bundle("slaves-0-2")
    proc = run(
        [sys.executable, "-c", TLS_CLIENT + GROUP_PROBE, endpoint, "r1", str(master), str(group), "0,1,2,3"], cwd=ROOT
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    keys = Keys("r1")
    seen = set(json.loads(proc.stdout.splitlines()[-1]))
    assert seen == {keys.answers(0, 2), *(keys.alive_slave(k) for k in (0, 1, 2))}, seen
