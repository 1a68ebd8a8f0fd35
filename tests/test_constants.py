"""A bound or status that two modules share is defined in one module and imported by the
others, read from the source with `ast`, and the importers see that one object."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from dsarsa.common import config, errors, wire
from dsarsa.deploy import up
from dsarsa.envsvc import gymworld

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("common", "envsvc", "slave", "master", "deploy")


def definitions(name: str) -> list[str]:
    """The files that assign `name` at module level."""
    found = []
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            for node in tree.body:
                targets = (
                    node.targets
                    if isinstance(node, ast.Assign)
                    else [node.target]
                    if isinstance(node, ast.AnnAssign)
                    else []
                )
                if any(isinstance(t, ast.Name) and t.id == name for t in targets):
                    found.append(str(path.relative_to(ROOT)))
    return found


def literals(text: str) -> list[str]:
    """The files holding the string literal `text` (or a raw-string spelling of it)."""
    found = []
    for folder in FOLDERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            if any(isinstance(n, ast.Constant) and n.value == text for n in ast.walk(tree)):
                found.append(str(path.relative_to(ROOT)))
    return found


@pytest.mark.parametrize(
    "name, home",
    [
        ("MAX_REWARD", "common/config.py"),
        ("EXIT_WORLD", "common/errors.py"),
    ],
)
def test_a_shared_constant_is_assigned_in_one_module(name, home):
    assert definitions(name) == [home]


def test_the_run_id_rule_is_written_once():
    assert literals(wire.RUN_ID.pattern) == ["common/wire.py"]


def test_the_importers_see_the_one_object():
    assert wire.MAX_REWARD is config.MAX_REWARD and gymworld.MAX_REWARD is config.MAX_REWARD
    assert up.EXIT_WORLD is errors.EXIT_WORLD and up.RUN_ID is wire.RUN_ID
