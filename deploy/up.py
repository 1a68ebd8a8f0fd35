"""`dsarsa up`: the distributed run on one machine: a router, the env service, the master
and the kmax+1 slaves, each role its own process (subprocess, never a fork of a Zenoh
process); the slaves --slaves-per-process to a process (default one).

Every process gets its own session and process group and one log file in the run folder;
the slave processes are spread over --cpus by affinity. Progress streams from the master.
Ctrl-C or SIGTERM stops everything, and no process is left behind.
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path
from typing import IO

from dsarsa.common.access import access_control, check_endpoint, endpoint_host, rate_limits
from dsarsa.common.config import RunConfig
from dsarsa.common.credentials import Authority
from dsarsa.common.errors import EXIT_LOG, EXIT_WORLD, ConfigError, require
from dsarsa.common.fileio import RESUME_MARK, atomic_write, read_bounded, write_probe
from dsarsa.common.journal import FILE_NAME as JOURNAL_FILE
from dsarsa.common.link import MAX_TICK_MS
from dsarsa.common.roles import MAX_K, parse_slaves, slaves_name
from dsarsa.common.wire import RUN_ID, Keys
from dsarsa.deploy.compose import check_config
from dsarsa.deploy.report import summary
from dsarsa.deploy.runargs import (
    add_master_arguments,
    add_run_arguments,
    check_out_path,
    config_from_args,
    defaulted,
    master_flags,
    master_options,
)

STOP_GRACE = 5.0
UP_FILE = "up.json"
"""The flags of a run, in its run folder, for --resume."""
MAX_UP_FILE = 1 << 20
"""Bytes: up.json is a few dozen flags."""
#: one BLAS thread per role: kmax+1 processes already share the CPUs.
CHILD_ENV = {
    **os.environ,
    **{v: os.environ.get(v, "1") for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")},
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p, out_required=False)  # under --resume, --out comes from up.json
    g = p.add_argument_group("distributed")
    g.add_argument(
        "--listen", help="router endpoint (default: a free tls/127.0.0.1 port, printed; tcp/ with --insecure)"
    )
    g.add_argument(
        "--insecure",
        action="store_true",
        help="plain TCP with no credentials and no access control (benchmarks, debugging)",
    )
    g.add_argument("--cpus", help="CPUs for the slave processes, e.g. 0,1 or 0-3, one each in turn (default: all)")
    g.add_argument(
        "--slaves-per-process",
        metavar="G",
        type=int,
        default=1,
        help="slaves hosted by one slave process, one zenoh session for them all (default "
        "%(default)s: a process per slave). Groups are consecutive ks, G to a process, cut at "
        "every external slave (a last group may be smaller); to the master each slave is "
        "still its own. A group's certificate is slaves-LO-HI and grants exactly its slaves' keys",
    )
    g.add_argument(
        "--external-slaves",
        metavar="K,LO-HI",
        default="",
        help="slaves not started here: they join from other hosts through the router; K is one "
        "slave (certificate slave-K), LO-HI one process hosting the slaves LO..HI (`dsarsa slave "
        "--k LO-HI`, certificate slaves-LO-HI). They are never in a group started here",
    )
    g.add_argument("--run-id", help="key namespace dsarsa/RUN_ID (default: random)")
    g.add_argument("--run-dir", help="folder for the logs (default: OUT without .json, plus .run)")
    g.add_argument("--tick-ms", type=float, default=0.0, help="real-time env: advance every T ms")
    g.add_argument(
        "--no-journal",
        action="store_true",
        help=f"write no run journal (default: RUN_DIR/{JOURNAL_FILE}, for `dsarsa replay` "
        "and for a restarted slave to rejoin from)",
    )
    g.add_argument(
        "--max-restarts",
        type=int,
        default=3,
        help="restarts of each process that dies mid-run (a slave, the env service, the "
        "master, the router); each rebuilds from the journal (default %(default)s; 0: none)",
    )
    g.add_argument(
        "--restart-backoff",
        type=float,
        default=0.5,
        help="seconds before a dead process's first restart, doubling each time (default %(default)s)",
    )
    g.add_argument(
        "--resume",
        metavar="RUNDIR",
        help="continue the run of RUNDIR, whose whole process tree was killed (dsarsa up "
        f"included), from its journal, with the flags it was started with ({UP_FILE}, "
        "--out included); another flag may be given only with the value it has there",
    )
    add_master_arguments(p)


def parse_cpus(text: str | None) -> list[int]:
    allowed = sorted(os.sched_getaffinity(0))
    if not text:
        return allowed
    cpus: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        require(
            lo.isdigit() and (not hi or hi.isdigit()) and int(lo) <= int(hi or lo) < 4096,
            f"--cpus must be like 0,1 or 0-3 (ranges low to high), got {text!r}",
        )
        cpus.extend(range(int(lo), int(hi or lo) + 1))
    bad = sorted(set(cpus) - set(allowed))
    require(not bad, f"--cpus {bad} not available here (allowed {allowed})")
    return sorted(set(cpus))


def external_processes(text: str, slave_ks: list[int]) -> list[tuple[int, ...]]:
    """The --external-slaves processes, each a K or LO-HI of the run's slaves, which up
    does not start; one named twice is one, a k in two of them is refused."""
    if not text:
        return []
    parts = text.split(",")
    require(
        all(re.fullmatch(r"\d+(-\d+)?", p) for p in parts),
        f"--external-slaves must be like 2,3 or 4-7, got {text!r}",
    )
    procs = sorted({parse_slaves(p, "--external-slaves") for p in parts})
    ks = [k for ks in procs for k in ks]
    bad = sorted({k for k in ks if k not in slave_ks})
    require(not bad, f"--external-slaves {bad} are not slaves of this run (its slaves are {slave_ks})")
    twice = sorted({k for k in ks if ks.count(k) > 1})
    require(not twice, f"--external-slaves {text!r}: slave(s) {twice} in two processes")
    return procs


def master_said(log_path: Path) -> str | None:
    """The master's last line of its own (`dsarsa master: ...`) in its log, which says why
    it ended, or None."""
    try:
        with open(log_path, "rb") as f:  # the log's last 64 KiB: the line is near its end
            f.seek(max(0, f.seek(0, os.SEEK_END) - (1 << 16)))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return None
    lines = [ln.removeprefix("dsarsa master: ") for ln in text.splitlines() if ln.startswith("dsarsa master: ")]
    return lines[-1] if lines else None


def master_reason(said: str | None, run_dir: Path) -> str:
    """Why the master ended, from its last line `said` without its resume hint (dsarsa up
    gives its own, with the run's folder), or where to look when it said nothing."""
    if said is None:
        return f"see {run_dir}/master.log"
    return said.partition(RESUME_MARK)[0]


def parse_external(text: str, slave_ks: list[int]) -> list[int]:
    """The --external-slaves ks: a subset of the run's slaves, which up does not start."""
    return sorted(k for ks in external_processes(text, slave_ks) for k in ks)


def slave_groups(slave_ks: list[int], external: list[int], per_process: int) -> list[tuple[int, ...]]:
    """The slave processes up starts: the run's slaves that are not external, in runs of
    consecutive ks (an external slave ends a run), each run cut into groups of
    `per_process` from its lowest k (its last group may be smaller)."""
    require(1 <= per_process <= MAX_K + 1, f"--slaves-per-process must be in [1, {MAX_K + 1}], got {per_process}")
    runs: list[list[int]] = []
    for k in sorted(slave_ks):
        if k in external:
            runs.append([])
        elif runs and runs[-1] and runs[-1][-1] == k - 1:
            runs[-1].append(k)
        else:
            runs.append([k])
    return [tuple(run[i : i + per_process]) for run in runs for i in range(0, len(run), per_process)]


_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In a child before exec: SIGTERM it when `dsarsa up` dies, even by SIGKILL (Linux)."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG)")


def read_own_results(out: Path, run_id: str) -> dict | None:
    """The results file if this run wrote it (its run id), else None: an older file at
    the same path is never shown as this run's."""
    try:
        data = json.loads(out.read_text())
    except (OSError, ValueError):
        return None
    own = isinstance(data, dict) and data.get("distributed", {}).get("run_id") == run_id
    return data if own else None


def free_endpoint(scheme: str = "tcp") -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"{scheme}/127.0.0.1:{s.getsockname()[1]}"


def process_name(ks: tuple[int, ...]) -> str:
    """A slave process's name in the run folder (its log, pids.json): slave3, slaves0-7."""
    return slaves_name(ks).replace("-", "", 1)


def slaves_arg(ks: tuple[int, ...]) -> str:
    """`dsarsa slave --k` of a slave process: K, or LO-HI."""
    return str(ks[0]) if len(ks) == 1 else f"{ks[0]}-{ks[-1]}"


def run_credentials(
    run_dir: Path,
    run_id: str,
    slave_ks: list[int],
    local: list[tuple[int, ...]],
    external: list[tuple[int, ...]],
    host: str,
) -> dict[str, list[str]]:
    """Each role's flags for a secure run: the run folder's CA (made once, then reused),
    a bundle per process started here (a group's names it, slaves-LO-HI), and the
    router's access-control policy: a subject per process, local or external."""
    authority = Authority.open(run_dir)
    policy = authority.folder / "acl.json"
    groups = [ks for ks in local + external if len(ks) > 1]
    atomic_write(policy, json.dumps(access_control(Keys(run_id), slave_ks, groups), indent=1))
    names = ["env", "master", *(slaves_name(ks) for ks in local)]
    flags = {name: ["--credentials", str(authority.bundle(name))] for name in names}
    flags["router"] = ["--credentials", str(authority.bundle("router", (host,))), "--acl", str(policy)]
    return flags


def run_files(
    args: argparse.Namespace,
    run_dir: Path,
    run_id: str,
    slave_ks: list[int],
    local: list[tuple[int, ...]],
    external: list[tuple[int, ...]],
    endpoint: str,
) -> dict[str, list[str]]:
    """The run folder's files before any process starts (up.json, unless resumed; the
    credentials and policy, unless --insecure; the router's rate limits), and each
    process's flags for them."""
    if args.resume:
        print(f"dsarsa up: resuming run {run_id} from {args.journal}", flush=True)
    else:
        save_flags(run_dir, args)
    if args.insecure:
        print("dsarsa up: INSECURE: plain TCP, no authentication, no access control", flush=True)
        creds = {name: ["--insecure"] for name in ("router", "env", "master", *map(slaves_name, local))}
    else:
        creds = run_credentials(run_dir, run_id, slave_ks, local, external, endpoint_host(endpoint))
    limits = run_dir / "limits.json"
    groups = [ks for ks in local + external if len(ks) > 1]
    atomic_write(limits, json.dumps(rate_limits(Keys(run_id), slave_ks, groups), indent=1))
    creds["router"] += ["--limits", str(limits)]
    return creds


def run_flags(args: argparse.Namespace) -> list[str]:
    """The `dsarsa run` flags of args, for the master."""
    out: list[str] = []
    for f in fields(RunConfig):
        v = getattr(args, f.name, None)
        if f.name == "terminal_update":
            out += [] if v else ["--no-terminal-update"]
        elif f.name in ("early_predict", "ack"):  # store_true flags
            out += [f"--{f.name.replace('_', '-')}"] if v else []
        elif v is not None:
            out += [f"--{f.name.replace('_', '-')}", str(v)]
    return out


class Fleet:
    """The processes of one run, each in its own session (process group)."""

    def __init__(self, run_dir: Path, append: bool = False):
        self.run_dir, self.append = run_dir, append
        self.procs: dict[str, subprocess.Popen] = {}
        self.argv: dict[str, list[str]] = {}
        self.cpus: dict[str, list[int] | None] = {}
        self.logs: list[IO[bytes]] = []

    def start(
        self, name: str, argv: list[str], cpus: list[int] | None = None, stdout=subprocess.DEVNULL
    ) -> subprocess.Popen:
        log = open(self.run_dir / f"{name}.log", "ab" if name in self.procs or self.append else "wb")
        self.logs.append(log)
        self.argv[name], self.cpus[name] = argv, cpus
        cmd = [sys.executable, "-m", "dsarsa.deploy.cli", *argv]

        def preexec() -> None:
            _die_with_parent()
            if cpus:
                os.sched_setaffinity(0, cpus)

        proc = subprocess.Popen(
            cmd,
            stdout=stdout,
            stderr=log,
            stdin=subprocess.DEVNULL,
            bufsize=0,
            start_new_session=True,
            preexec_fn=preexec,
            env=CHILD_ENV,
        )
        self.procs[name] = proc
        try:
            atomic_write(self.run_dir / "pids.json", json.dumps({n: p.pid for n, p in self.procs.items()}))
        except OSError as exc:  # a full disk: the processes run on; only the record is stale
            print(f"  cannot write {self.run_dir / 'pids.json'} ({exc.strerror or exc})", flush=True)
        return proc

    def signal(self, names, sig) -> None:
        for n in names:
            p = self.procs[n]
            if p.poll() is None:
                try:
                    os.killpg(p.pid, sig)
                except ProcessLookupError:
                    pass

    def wait(self, names, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        for n in names:
            try:
                self.procs[n].wait(max(deadline - time.monotonic(), 0.01))
            except subprocess.TimeoutExpired:
                return False
        return True

    def stop(self, names, grace: float = STOP_GRACE) -> None:
        """SIGTERM the groups, then SIGKILL whatever is left after `grace` seconds."""
        names = [n for n in names if n in self.procs]
        self.signal(names, signal.SIGTERM)
        if not self.wait(names, grace):
            self.signal(names, signal.SIGKILL)
            self.wait(names, grace)
        for n in names:  # children a role may have left in its group
            try:
                os.killpg(self.procs[n].pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def close(self) -> None:
        self.stop(list(self.procs))
        for log in self.logs:
            log.close()


def _read_line(proc: subprocess.Popen, timeout: float) -> str | None:
    assert proc.stdout is not None, "the router and the master are started with stdout=PIPE"
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout):
            return None
        return proc.stdout.readline().decode(errors="replace")
    finally:
        sel.close()


def _terminate(signum, frame) -> None:
    raise KeyboardInterrupt


#: Flags that name a file or folder: up.json holds them absolute, so a resume from any
#: folder finds the run's files.
PATH_FLAGS = ("out", "run_dir", "journal")


def save_flags(run_dir: Path, args: argparse.Namespace) -> None:
    """The run's flags (JSON scalars of args; paths absolute), for --resume."""
    flags = {
        k: v
        for k, v in sorted(vars(args).items())
        if not k.startswith("_") and k != "resume" and (v is None or isinstance(v, (str, int, float, bool)))
    }
    for k in PATH_FLAGS:
        if flags.get(k):
            flags[k] = str(Path(str(flags[k])).resolve())
    atomic_write(run_dir / UP_FILE, json.dumps({"format": "dsarsa-up/1", "flags": flags}, indent=1))


def _flags() -> tuple[dict, dict]:
    """Every flag of `dsarsa up`: its default, and its name on the command line, by dest."""
    p = argparse.ArgumentParser()
    add_arguments(p)
    return vars(p.parse_args([])), {a.dest: a.option_strings[-1] for a in p._actions if a.option_strings}


def _same(key: str, given, saved) -> bool:
    if key in PATH_FLAGS and isinstance(given, str) and isinstance(saved, str):
        return Path(given).resolve() == Path(saved).resolve()
    return given == saved


def load_flags(args: argparse.Namespace) -> None:
    """--resume RUNDIR: the flags of that run replace the command line's. A flag given with
    another value than the run's is refused, naming it: the journal holds the run those
    flags made, so a resume goes on with them or not at all."""
    run_dir = Path(args.resume)
    path = run_dir / UP_FILE
    require(path.is_file(), f"--resume {args.resume!r}: no {UP_FILE} there (not a run folder of dsarsa up)")
    try:
        saved = json.loads(read_bounded(path, MAX_UP_FILE, UP_FILE))
    except (ValueError, RecursionError):
        saved = None
    flags = saved.get("flags") if isinstance(saved, dict) and saved.get("format") == "dsarsa-up/1" else None
    if not isinstance(flags, dict):
        raise ConfigError(f"--resume {args.resume!r}: {path} is not a {UP_FILE} of dsarsa up")
    require(bool(flags.get("journal")), f"--resume {args.resume!r}: that run wrote no journal (--no-journal)")
    require(Path(flags["journal"]).is_file(), f"--resume {args.resume!r}: its journal {flags['journal']} is gone")
    defaults, names = _flags()
    if args.run_dir is not None:
        require(
            _same("run_dir", args.run_dir, str(run_dir)),
            f"--run-dir {args.run_dir!r} contradicts --resume {args.resume!r} (the run folder is the one resumed)",
        )
    for k, v in vars(args).items():
        if (
            k in flags
            and k in names
            and k not in ("resume", "run_dir")
            and v != defaults.get(k)
            and not _same(k, v, flags[k])
        ):
            given = names[k] if isinstance(v, bool) else f"{names[k]} {v!r}"
            raise ConfigError(
                f"--resume {args.resume!r}: {given} contradicts the run's {UP_FILE} "
                f"({k} {flags[k]!r}); --resume takes every flag from there"
            )
    for k, v in flags.items():
        if hasattr(args, k):
            setattr(args, k, v)
    args.run_dir = str(run_dir)


def resume_hint(args: argparse.Namespace, run_dir: Path) -> str:
    """How to go on with a run that ended early: its resume command, when it has a journal."""
    if not (args.journal and Path(args.journal).is_file()):
        return ""
    return f"; once the cause is fixed, resume the run: dsarsa up --resume {run_dir}"


class GoneQuiet:
    """dsarsa up's stdout, which may be a pipe whose reader goes away (`dsarsa up ... |
    head`): from the first failed write on, nothing more is written there (the stream's
    descriptor is pointed at /dev/null) and the run goes on."""

    def __init__(self, inner: IO[str]):
        self.inner, self.gone = inner, False

    def write(self, text: str) -> int:
        if not self.gone:
            try:
                return self.inner.write(text)
            except OSError:
                self._lose()
        return len(text)

    def flush(self) -> None:
        if not self.gone:
            try:
                self.inner.flush()
            except OSError:
                self._lose()

    def _lose(self) -> None:
        self.gone = True
        try:
            null = os.open(os.devnull, os.O_WRONLY)
            os.dup2(null, self.inner.fileno())
            os.close(null)
        except (OSError, ValueError):
            pass

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


def main(args: argparse.Namespace) -> int:
    stdout = sys.stdout
    sys.stdout = GoneQuiet(stdout)
    try:
        return run_up(args)
    finally:
        sys.stdout = stdout


def run_up(args: argparse.Namespace) -> int:
    """`dsarsa up`: check every flag, start the run's processes, watch them, and report."""
    if args.resume:
        load_flags(args)
    require(
        args.out is not None,
        f"--out FILE.json is required (unless --resume RUN_DIR, which takes it from the run's {UP_FILE})",
    )
    cfg = config_from_args(args)
    check_config(cfg)  # a bad maze file fails here, once
    out = check_out_path(args.out)
    master_options(args, out)  # the master's flags, checked before any process starts
    require(0 <= args.tick_ms <= MAX_TICK_MS, f"--tick-ms must be in [0, {MAX_TICK_MS:g}], got {args.tick_ms}")
    require(not (args.no_journal and args.journal), "--journal and --no-journal are exclusive")
    require(0 <= args.max_restarts <= 1000, f"--max-restarts must be in [0, 1000], got {args.max_restarts}")
    require(0 <= args.restart_backoff <= 600, f"--restart-backoff must be in [0, 600] s, got {args.restart_backoff}")
    cpus = parse_cpus(args.cpus)
    external_procs = external_processes(args.external_slaves, cfg.slave_ks)
    external = parse_external(args.external_slaves, cfg.slave_ks)
    local = slave_groups(cfg.slave_ks, external, args.slaves_per_process)
    host = {k: process_name(ks) for ks in local for k in ks}  # the process hosting slave k
    run_id = args.run_id = args.run_id or os.urandom(4).hex()
    require(RUN_ID.match(run_id) is not None, f"--run-id must be 1 to 64 letters, digits, _ or -, got {run_id!r}")
    scheme = "tcp" if args.insecure else "tls"
    endpoint = args.listen or free_endpoint(scheme)
    check_endpoint(endpoint, secure=not args.insecure)
    require(
        not endpoint.endswith(":0"),
        f"--listen {endpoint!r}: port 0 makes the router pick one "
        "the roles cannot know; name a port, or leave --listen out for a free one",
    )
    require(
        args.insecure or endpoint_host(endpoint) not in ("0.0.0.0", "::", ""),
        f"--listen {endpoint!r}: name the address the roles dial (it goes into the router's "
        "certificate), not a wildcard",
    )
    run_dir = Path(args.run_dir) if args.run_dir else out.with_suffix(".run")
    require(not run_dir.exists() or run_dir.is_dir(), f"--run-dir {str(run_dir)!r} exists and is not a folder")
    if args.journal is None and not args.no_journal:
        args.journal = str(run_dir / JOURNAL_FILE)  # master_flags passes it on
    try:
        run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)  # logs name the run id and port
        creds = run_files(args, run_dir, run_id, cfg.slave_ks, local, external_procs, endpoint)
    except OSError as exc:  # a full disk or a read-only folder, before any process starts
        raise ConfigError(f"--run-dir {str(run_dir)!r} cannot be written ({exc.strerror or exc})") from None
    print(f"dsarsa up: run {run_id}, router {endpoint}, logs in {run_dir}/", flush=True)
    signal.signal(signal.SIGTERM, _terminate)
    fleet = Fleet(run_dir, append=bool(args.resume))
    t0 = time.perf_counter()
    role = ["--run-id", run_id, "--connect", endpoint]
    failed: dict[str, int] = {}
    said = None  # the master's last line of its own, as it came on its stdout
    try:
        router = fleet.start(
            "router", ["router", "--run-id", run_id, "--listen", endpoint, *creds["router"]], stdout=subprocess.PIPE
        )
        line = _read_line(router, 20.0)
        if not line or not line.startswith("ready"):
            raise ConfigError(f"the router did not start on {endpoint} (see {run_dir}/router.log)")
        env_flags = ["--tick-ms", str(args.tick_ms)]
        if args.link_latency_ms:
            env_flags += ["--link-latency-ms", args.link_latency_ms]
        fleet.start("env", ["envsvc", *role, *env_flags, *creds["env"]], cpus)
        if external:
            issue = (
                ""
                if args.insecure
                else f"dsarsa credentials issue --run {run_dir} --role slave --k K --out BUNDLE, then "
            )
            print(
                f"dsarsa up: waiting for external slave(s) k={','.join(map(slaves_arg, external_procs))}: {issue}"
                f"dsarsa slave --k K --run-id {run_id} --connect {endpoint} "
                + ("--insecure" if args.insecure else "--credentials BUNDLE"),
                flush=True,
            )
        for i, ks in enumerate(local):  # round-robin over the CPUs, a process at a time
            argv = ["slave", "--k", slaves_arg(ks), *role, *creds[slaves_name(ks)]]
            fleet.start(process_name(ks), argv, [cpus[i % len(cpus)]])
        master_argv = [
            "master",
            *run_flags(args),
            *role,
            *master_flags(args),
            *creds["master"],
            "--out",
            str(out),
            *(["--resume"] if args.resume else []),
        ]
        master = fleet.start("master", master_argv, cpus, stdout=subprocess.PIPE)
        others = [n for n in fleet.procs if n != "master"]
        restarts: dict[str, int] = {}
        due: dict[str, float] = {}  # a dead process's restart time (backoff)

        def recoverable(n: str, rc: int) -> bool:
            """Whether a process that died mid-run is restarted: it rebuilds from the
            journal (the router's clients reconnect to it by themselves)."""
            if restarts.get(n, 0) >= args.max_restarts or rc == EXIT_LOG:  # a log that failed fails again
                return False
            if n == "master":  # killed; an error of its own is its answer
                return rc < 0 and bool(args.journal)
            if n == "env":  # real time cannot be replayed
                return rc != EXIT_WORLD and bool(args.journal) and not args.tick_ms
            return True

        def died(n: str, rc: int) -> None:
            if recoverable(n, rc):
                used = restarts.get(n, 0)
                wait = args.restart_backoff * 2**used
                due[n] = time.monotonic() + wait
                print(
                    f"  {n} exited with status {rc}; restarting it in {wait:g} s "
                    f"({used + 1} of {args.max_restarts}; log: {run_dir}/{n}.log)",
                    flush=True,
                )
            else:
                failed[n] = rc
                print(f"  {n} exited with status {rc} (log: {run_dir}/{n}.log)", flush=True)

        while True:
            line = None
            if "master" in due:
                time.sleep(0.1)
            else:
                line = _read_line(master, 0.1 if due else 0.5)
            if line and line.startswith("dsarsa master: "):  # why it ended: said once, below
                said = line.rstrip().removeprefix("dsarsa master: ")
            elif line:
                print(f"  {line.rstrip()}", flush=True)
                asked = re.fullmatch(r"restart slave (\d+)", line.strip())
                if asked and int(asked[1]) in host:  # silent past --slave-timeout: kill its process
                    fleet.signal([host[int(asked[1])]], signal.SIGKILL)
                elif line.strip() == "restart router" and "router" not in due and "router" not in failed:
                    # The bus is silent with every role present: the router, which every
                    # message passes through, is killed and restarted (died(), below).
                    print("  the bus is silent with every role present: restarting the router", flush=True)
                    fleet.signal(["router"], signal.SIGKILL)
            for n in others:
                rc = fleet.procs[n].poll()
                if rc in (None, 0) or n in failed or n in due or master.poll() is not None:
                    continue
                died(n, rc)
            for n, t in list(due.items()):
                if time.monotonic() >= t:
                    del due[n]
                    restarts[n] = restarts.get(n, 0) + 1
                    if n == "master":  # it resumes from the journal
                        argv = [*fleet.argv[n], *([] if "--resume" in fleet.argv[n] else ["--resume"])]
                        master = fleet.start(n, argv, fleet.cpus[n], stdout=subprocess.PIPE)
                    else:  # it rejoins from the journal
                        fleet.start(n, fleet.argv[n], fleet.cpus[n])
            if "master" not in due and (line == "" or (line is None and master.poll() is not None)):
                rc = master.wait()
                if rc == 0 or "master" in failed:
                    break
                died("master", rc)
                if "master" in failed:
                    break
        master.wait()
        if master.returncode != 0:
            failed["master"] = master.returncode
        roles = [n for n in others if n != "router"]  # the router is stopped by close()
        if not fleet.wait(roles, STOP_GRACE):
            print("  some roles did not stop on Stop; stopping them", flush=True)
        for n in roles:
            rc = fleet.procs[n].poll()
            if rc not in (None, 0) and n not in failed:
                failed[n] = rc
    except KeyboardInterrupt:
        print("dsarsa up: interrupted, stopping every process", file=sys.stderr, flush=True)
        if "master" in fleet.procs:
            fleet.stop(["master"])
        fleet.close()
        return 130
    except OSError as exc:  # a process cannot be (re)started: its log cannot be opened, or no fork
        named = f" {exc.filename}" if exc.filename else ""
        print(
            f"dsarsa up: cannot start a process of the run:{named} ({exc.strerror or exc}){resume_hint(args, run_dir)}",
            file=sys.stderr,
            flush=True,
        )
        if "master" in fleet.procs:
            fleet.stop(["master"])  # it writes what it has
        fleet.close()
        return 1
    finally:
        fleet.close()
    data = read_own_results(out, run_id)
    why = master_reason(said or master_said(run_dir / "master.log"), run_dir)
    again = resume_hint(args, run_dir)
    if data is None:
        print(f"dsarsa up: the master wrote no results for run {run_id}: {why}{again}", file=sys.stderr)
        failed.setdefault("master", -1)
    else:
        print(summary(data, time.perf_counter() - t0, defaulted(args)))
        dist = data.get("distributed", {})
        drops = {r: d for r, d in dist.get("drops", {}).items() if d}
        print(f"  drops: {drops or 'none'}")
        for ev in dist.get("events", [])[:20]:
            print(f"  event: {ev}")
        if dist.get("error"):
            print(f"  error: {dist['error']}{again}")
        elif "master" in failed:  # the results on disk are of its last finished run
            print(f"dsarsa up: the master ended with status {failed['master']}: {why}{again}", file=sys.stderr)
        print(f"  results: {out}")
        if args.journal:
            where = run_dir if Path(args.journal) == run_dir / JOURNAL_FILE else args.journal
            print(f"  journal: {args.journal} (check it: dsarsa replay {where})")
    unlogged = [n for n, rc in failed.items() if rc == EXIT_LOG]
    if unlogged:
        why = write_probe(run_dir) or "a write failed"
        logs = ", ".join(str(run_dir / f"{n}.log") for n in unlogged)
        print(f"dsarsa up: cannot write the log(s) {logs} ({why})", file=sys.stderr)
    if failed:
        print(
            "dsarsa up: failed roles: " + ", ".join(f"{n} (status {rc})" for n, rc in failed.items()), file=sys.stderr
        )
        return 1
    return 0
