"""The layers point one way (README, Layout): checked on the import graph of the source tree.

``flightstack`` is the pure core: none of its modules imports a process package or a socket,
process or event-loop module; the one exception is ``flightstack/cli.py``, the composition root
of the `mars` command, which reaches the processes only inside functions (lazily, per
subcommand). ``leader``, ``follower``, ``sim_bridge`` and ``mocap`` import the core and never
each other.
The checker is run on the real tree and on small trees with one crossed import each, so a check
that could not fail would fail here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import REPO

PROCESSES = ("leader", "follower", "sim_bridge", "mocap")
CORE = "flightstack"
COMPOSITION_ROOT = "flightstack/cli.py"
# what the pure core may not use: it has no sockets, processes or event loops of its own
CORE_BANNED = ("socket", "selectors", "subprocess", "multiprocessing", "asyncio", "threading")


def _imports(tree: ast.Module) -> list[tuple[str, int, bool]]:
    """(top-level module, line, at module level) of every import in a parsed file."""
    found = []
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        for name in names:
            found.append((name.split(".")[0], node.lineno, id(node) in top_level))
    return found


def layer_violations(root: Path) -> list[str]:
    """Every import under ``root`` that crosses a layer, as 'path:line: what'."""
    bad = []
    for package in (CORE, *PROCESSES):
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            for module, line, module_level in _imports(ast.parse(path.read_text(), rel)):
                where = f"{rel}:{line}"
                if package == CORE:
                    if module in PROCESSES and rel != COMPOSITION_ROOT:
                        bad.append(f"{where}: the core imports the process package {module}")
                    elif module in PROCESSES and module_level:
                        bad.append(f"{where}: the composition root imports {module} at module "
                                   "level (only lazily, inside a subcommand)")
                    elif module in CORE_BANNED and rel != COMPOSITION_ROOT:
                        bad.append(f"{where}: the core uses {module}")
                elif module in PROCESSES and module != package:
                    bad.append(f"{where}: {package} imports the process package {module}")
    return bad


def test_the_source_tree_keeps_its_layers() -> None:
    assert layer_violations(REPO) == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for package in (CORE, *PROCESSES):
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    for rel, text in files.items():
        (tmp_path / rel).write_text(text)
    return tmp_path


@pytest.mark.parametrize(("files", "expected"), [
    ({"flightstack/control.py": "from sim_bridge.physics import X\n"},
     "the core imports the process package sim_bridge"),
    ({"flightstack/estimation.py": "def f():\n    import leader.app\n"},
     "the core imports the process package leader"),
    ({"flightstack/link.py": "import socket\n"}, "the core uses socket"),
    ({"flightstack/cli.py": "from follower.cli import main\n"}, "only lazily"),
    ({"follower/cli.py": "from leader.cli import read_key\n"},
     "follower imports the process package leader"),
    ({"leader/app.py": "def f():\n    from sim_bridge.closed_loop import RunSpec\n"},
     "leader imports the process package sim_bridge"),
])
def test_a_deliberately_crossed_import_is_caught(tmp_path, files, expected) -> None:
    found = layer_violations(_tree(tmp_path, files))
    assert len(found) == 1 and expected in found[0], found


def test_allowed_imports_are_not_flagged(tmp_path) -> None:
    files = {"flightstack/cli.py": "import subprocess\ndef f():\n    from leader.cli import x\n",
             "leader/app.py": "from flightstack.control import make_flight_controller\n"
                              "from leader.scheduling import pin_process\n",
             "sim_bridge/server.py": "import socket\nfrom flightstack.pacing import Pacer\n"}
    assert layer_violations(_tree(tmp_path, files)) == []
