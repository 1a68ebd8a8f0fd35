"""Which code produced a file: the package version and, from a git checkout, its commit,
with the Python, numpy and zenoh versions. Results files, summary.json and the journal
header record it; `dsarsa replay` compares it.

Read without importing zenoh (its distribution's metadata is enough) and without running
git: the commit is read from the checkout's .git files, if there are any.
"""

from __future__ import annotations

import platform
from functools import cache
from importlib import metadata
from pathlib import Path

#: The package version when dsarsa is not installed (run from a bare source tree).
UNKNOWN = "unknown"


def _dist_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return UNKNOWN


def version() -> str:
    """dsarsa's version, as installed."""
    return _dist_version("dsarsa")


def _git_commit(start: Path) -> str | None:
    """The commit checked out in the git work tree holding `start`, or None (not a
    checkout, or one whose files cannot be read)."""
    for folder in (start, *start.parents):
        git = folder / ".git"
        if git.is_file():  # a worktree: "gitdir: PATH"
            text = git.read_text(encoding="utf-8").strip()
            if not text.startswith("gitdir:"):
                return None
            git = (folder / text[len("gitdir:") :].strip()).resolve()
        if not git.is_dir():
            continue
        try:
            head = (git / "HEAD").read_text(encoding="utf-8").strip()
            if not head.startswith("ref:"):
                return head or None  # a detached HEAD
            ref = head[len("ref:") :].strip()
            common = git
            if (git / "commondir").is_file():
                common = (git / (git / "commondir").read_text(encoding="utf-8").strip()).resolve()
            for base in (git, common):
                if (base / ref).is_file():
                    return (base / ref).read_text(encoding="utf-8").strip() or None
            packed = common / "packed-refs"
            if packed.is_file():
                for line in packed.read_text(encoding="utf-8").splitlines():
                    sha, _, name = line.partition(" ")
                    if name == ref:
                        return sha
        except OSError:
            return None
        return None
    return None


@cache
def provenance() -> dict[str, str | None]:
    """{dsarsa, commit, python, numpy, zenoh}: the code and the versions of this process.
    `commit` is None unless the package runs from a git checkout."""
    return {
        "dsarsa": version(),
        "commit": _git_commit(Path(__file__).resolve().parent),
        "python": platform.python_version(),
        "numpy": _dist_version("numpy"),
        "zenoh": _dist_version("eclipse-zenoh"),
    }


def describe(recorded: dict | None = None) -> str:
    """A provenance on one line, this process's by default:
    "dsarsa 0.1.0 (commit 3c33e7d4a1b2, Python 3.11.7, numpy 2.4.6, zenoh 1.10.2)"."""
    p = provenance() if recorded is None else recorded
    sha = p.get("commit")
    commit = f"commit {str(sha)[:12]}, " if sha else ""
    return (
        f"dsarsa {p.get('dsarsa')} ({commit}Python {p.get('python')}, numpy {p.get('numpy')}, zenoh {p.get('zenoh')})"
    )


def differences(recorded: object, current: dict[str, str | None] | None = None) -> list[str]:
    """What differs between a recorded provenance and this process's, one phrase each
    ("numpy 2.4.6 recorded, 2.3.0 here"); a missing or malformed record is one phrase."""
    here = provenance() if current is None else current
    if not isinstance(recorded, dict):
        return ["no code version recorded"]
    return [
        f"{key} {recorded.get(key)} recorded, {value} here" for key, value in here.items() if recorded.get(key) != value
    ]
