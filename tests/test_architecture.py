"""The import contract (docs/ARCHITECTURE.md), read from the source with `ast`:

* the pure core imports no zenoh and no I/O module, and calls no open/print/input;
* only the role services and the one transport helper import zenoh;
* a role (envsvc, slave, master) imports only itself and common, never another role or deploy;
* common imports no role (deploy/ composes them);
* no import of a dsarsa module is deferred into a function, and there is no import cycle.

Each process's whole import closure, run in a subprocess: the env service loads no slave
or master code, a slave no env or master code, the master no slave code, and the
commands that never touch the bus (run, plot, figures, replay, --help) never import zenoh.

And the installed layout: one `dsarsa` namespace, no generic top-level name.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("common", "envsvc", "slave", "master", "deploy")
ROLES = ("envsvc", "slave", "master")
#: The shell: everything else is the pure core.
#: (journal writes and reads the run journal's file; master.replay folds one back and
#: master.resume reads it and the results file to resume; the env's builder reads maze
#: files; the results schema is written to a file.)
SHELL = {
    "dsarsa.common.transport",
    "dsarsa.common.control",
    "dsarsa.common.credentials",
    "dsarsa.common.journal",
    "dsarsa.common.fileio",
    "dsarsa.common.provenance",
    "dsarsa.master.replay",
    "dsarsa.master.resume",
    "dsarsa.master.results",
    "dsarsa.envsvc.build",
}
ZENOH_ALLOWED = {"dsarsa.common.transport"}
IO_MODULES = {
    "os",
    "sys",
    "io",
    "socket",
    "subprocess",
    "threading",
    "time",
    "pathlib",
    "shutil",
    "select",
    "selectors",
    "signal",
    "multiprocessing",
    "asyncio",
    "logging",
    "tempfile",
    "stat",
    "urllib",
    "http",
    "importlib",
    "json",
    "concurrent",
    "queue",
    "zenoh",
    "datetime",
    "random",
    "uuid",
    "secrets",
    "builtins",
    "cryptography",
}
IO_CALLS = {"open", "print", "input", "breakpoint", "__import__", "exec", "eval", "compile", "import_module"}
#: numpy.random names a pure module may use: Generators it is handed or derives, never the global RNG.
NP_RANDOM_OK = {"Generator", "PCG64", "SeedSequence"}


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["dsarsa", *parts])


def is_shell(name: str) -> bool:
    return name in SHELL or name.endswith(".service") or name.startswith("dsarsa.deploy")


class Imports(ast.NodeVisitor):
    """(module imported, line, inside a function?) for every import of one file."""

    def __init__(self, name: str):
        self.name, self.found, self.calls, self.depth = name, [], [], 0

    def _function(self, node) -> None:
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_If(self, node: ast.If) -> None:
        """An `if TYPE_CHECKING:` block's imports are for the type checker only: they load
        nothing at run time."""
        if isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            for child in node.orelse:
                self.visit(child)
            return
        self.generic_visit(node)

    def visit_Import(self, node: ast.Import) -> None:
        for a in node.names:
            self.found.append((a.name, node.lineno, self.depth > 0))

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        base = node.module or ""
        if node.level:  # relative: resolve against this package
            pkg = self.name.split(".")[: -node.level]
            base = ".".join([*pkg, base]) if base else ".".join(pkg)
        self.found.append((base, node.lineno, self.depth > 0))
        for a in node.names:  # `from dsarsa import slave` imports dsarsa.slave
            self.found.append((f"{base}.{a.name}", node.lineno, self.depth > 0))

    def visit_Call(self, node: ast.Call) -> None:
        f = node.func
        if isinstance(f, ast.Name) and f.id in IO_CALLS or (isinstance(f, ast.Attribute) and f.attr == "import_module"):
            self.calls.append((f.id if isinstance(f, ast.Name) else f.attr, node.lineno))
        if (
            isinstance(f, ast.Attribute)
            and isinstance(f.value, ast.Attribute)
            and f.value.attr == "random"
            and isinstance(f.value.value, ast.Name)
            and f.value.value.id in ("np", "numpy")
            and f.attr not in NP_RANDOM_OK
        ):
            self.calls.append((f"np.random.{f.attr}", node.lineno))
        self.generic_visit(node)


def scan(root: Path = ROOT) -> dict[str, Imports]:
    out = {}
    for folder in FOLDERS:
        for path in sorted((root / folder).rglob("*.py")):
            name = module_name(path) if root == ROOT else module_name(ROOT / path.relative_to(root))
            v = Imports(name)
            v.visit(ast.parse(path.read_text(encoding="utf-8"), str(path)))
            out[name] = v
    return out


def violations(mods: dict[str, Imports]) -> list[str]:
    bad = []
    for name, v in mods.items():
        pkg = name.split(".")[1]
        # `from X import name` is a module import only where X.name is one of ours.
        found = [
            (t, line, d)
            for t, line, d in v.found
            if not (t.startswith("dsarsa.") and t.count(".") >= 2 and t not in mods and t.rsplit(".", 1)[0] in mods)
        ]
        for target, line, deferred in found:
            top = target.split(".")[0]
            where = f"{name}:{line} imports {target}"
            if top == "zenoh" and not (name in ZENOH_ALLOWED or name.endswith(".service")):
                bad.append(f"{where}: only the role services and common.transport import zenoh")
            if not is_shell(name) and top in IO_MODULES:
                bad.append(f"{where}: the pure core does no I/O")
            if target.startswith("dsarsa."):
                other = target.split(".")[1]
                if deferred:
                    bad.append(f"{where} inside a function: no deferred imports of our modules")
                if pkg in ROLES and other != pkg and other != "common":
                    bad.append(f"{where}: a role imports only itself and common")
                if pkg == "common" and other in ROLES:
                    bad.append(f"{where}: common imports no role")
                if not is_shell(name) and target in mods and is_shell(target):
                    bad.append(f"{where}: the pure core imports no shell module")
        if not is_shell(name):
            bad += [f"{name}:{line} calls {fn}(): the pure core does no I/O" for fn, line in v.calls]
    return bad + cycles(mods)


def cycles(mods: dict[str, Imports]) -> list[str]:
    """Import cycles among our modules (module-level imports), by depth-first search."""
    graph = {
        n: sorted({t for t, _, d in v.found if not d and t in mods and t != n and t != "dsarsa"})
        for n, v in mods.items()
    }
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    found: list[str] = []

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        stack.append(n)
        for m in graph[n]:
            if state.get(m) == 1:
                found.append(" -> ".join(stack[stack.index(m) :] + [m]))
            elif m not in state:
                visit(m, stack)
        stack.pop()
        state[n] = 2

    for n in graph:
        if n not in state:
            visit(n, [])
    return [f"import cycle: {c}" for c in found]


def test_the_import_contract_holds():
    mods = scan()
    assert "dsarsa.master.loop" in mods and "dsarsa.deploy.compose" in mods
    assert violations(mods) == []


@pytest.mark.parametrize(
    "module, line, rule",
    [
        ("envsvc/worlds.py", "import zenoh", "only the role services"),
        ("slave/bank.py", "import time", "the pure core does no I/O"),
        ("master/choice.py", "from dsarsa.slave.bank import DSarsaBank", "a role imports only itself"),
        ("slave/kernel.py", "from dsarsa.deploy.report import summary", "a role imports only itself"),
        ("common/wire.py", "from dsarsa.envsvc.core import EnvCore", "common imports no role"),
        ("common/control.py", "from dsarsa.slave.build import build_learner", "common imports no role"),
        ("master/core.py", "def f():\n    from dsarsa.master.choice import Master", "no deferred imports"),
        ("common/errors.py", "from dsarsa.common.config import RunConfig", "import cycle"),
        ("envsvc/core.py", "def f():\n    print('hi')", "calls print()"),
        ("master/loop.py", "from dsarsa import slave", "a role imports only itself"),
        ("common/wire.py", "from dsarsa.common import journal", "the pure core imports no shell module"),
        ("master/choice.py", "from dsarsa.common.transport import Inbox", "the pure core imports no shell"),
        ("slave/bank.py", "x = __import__('zenoh')", "calls __import__()"),
        ("master/core.py", "import importlib\nm = importlib.import_module('dsarsa.slave.bank')", "import_module"),
        ("envsvc/worlds.py", "import datetime", "the pure core does no I/O"),
        ("slave/policies.py", "def f():\n    return np.random.rand()", "np.random.rand"),
    ],
)
def test_the_contract_catches_a_forbidden_import(tmp_path, module, line, rule):
    """Copy the tree, add one forbidden line, and the contract names it."""
    for folder in FOLDERS:
        for path in (ROOT / folder).rglob("*.py"):
            dest = tmp_path / path.relative_to(ROOT)
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_text(path.read_text(encoding="utf-8"), encoding="utf-8")
    target = tmp_path / module
    target.write_text(target.read_text(encoding="utf-8") + "\n" + line + "\n", encoding="utf-8")
    found = violations(scan(tmp_path))
    assert any(rule in v for v in found), found


def test_the_wheel_installs_one_dsarsa_namespace(tmp_path):
    """The built wheel's top-level names: dsarsa only (and its dist-info). Built from a
    copy of the sources, so a stale build/ folder of this checkout cannot leak into it."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for folder in FOLDERS:
        shutil.copytree(ROOT / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    (wheel,) = tmp_path.glob("dsarsa-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"dsarsa"}
    packages = [p.parent.relative_to(ROOT) for f in FOLDERS for p in (ROOT / f).rglob("__init__.py")]
    assert len(packages) > len(FOLDERS)  # subpackages too (deploy/repro, ...)
    for pkg in packages:  # every package of the tree is shipped
        assert f"dsarsa/{pkg.as_posix()}/__init__.py" in names, pkg
    assert "dsarsa/envsvc/data/wmaze.txt" in names
    assert (
        "dsarsa.deploy.cli:main"
        in zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("entry_points.txt"))).decode()
    )


def test_installed_dsarsa_imports_and_common_does_not(tmp_path):
    """From outside the repository, dsarsa.master imports and a bare `common` does not."""
    ok = subprocess.run(
        [sys.executable, "-c", "import dsarsa.master, dsarsa.deploy.compose"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    for generic in ("common", "master", "slave", "envsvc", "deploy"):
        no = subprocess.run([sys.executable, "-c", f"import {generic}"], cwd=tmp_path, capture_output=True, text=True)
        assert no.returncode != 0 and "ModuleNotFoundError" in no.stderr, generic


# -- each process's import closure ---------------------------------------------------------

_LOADED = """
import sys
from dsarsa.deploy import cli
try:
    cli.main(sys.argv[2:])
except SystemExit:
    pass
open(sys.argv[1], "w").write("\\n".join(sorted(sys.modules)))
"""


def loaded(tmp_path: Path, *argv: str) -> set[str]:
    """The modules a `dsarsa ARGV` process has loaded once its command's module is in
    (with --help, before it does any work). Imports are never deferred into functions
    (the contract above), so this is the process's whole closure."""
    out = tmp_path / "modules.txt"
    proc = subprocess.run(
        [sys.executable, "-c", _LOADED, str(out), *argv], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert proc.returncode == 0 and out.is_file(), proc.stderr
    return set(out.read_text().split())


def ours(mods: set[str], *packages: str) -> list[str]:
    return sorted(m for m in mods if any(m == p or m.startswith(p + ".") for p in packages))


def test_the_env_service_loads_no_slave_and_no_master_code(tmp_path):
    mods = loaded(tmp_path, "envsvc", "--help")
    assert "dsarsa.envsvc.service" in mods and "zenoh" in mods
    assert ours(mods, "dsarsa.slave", "dsarsa.master") == []


def test_a_slave_loads_no_env_and_no_master_code(tmp_path):
    mods = loaded(tmp_path, "slave", "--help")
    assert "dsarsa.slave.service" in mods and "dsarsa.slave.bank" in mods
    assert ours(mods, "dsarsa.envsvc", "dsarsa.master") == []


def test_the_master_loads_no_slave_code(tmp_path):
    mods = loaded(tmp_path, "master", "--help")
    assert "dsarsa.master.service" in mods
    assert ours(mods, "dsarsa.slave") == []


@pytest.mark.parametrize(
    "argv",
    [("--help",), ("run", "--help"), ("plot", "--help"), ("figures", "--help"), ("replay", "--help"), ("--version",)],
)
def test_the_commands_off_the_bus_never_import_zenoh(tmp_path, argv):
    mods = loaded(tmp_path, *argv)
    assert ours(mods, "zenoh", "dsarsa.common.transport") == []
    if argv[0] != "--help" and argv[0] != "--version":
        assert f"dsarsa.deploy.{dict(run='runcmd', plot='plotcmd', replay='replaycmd').get(argv[0], argv[0])}" in mods
