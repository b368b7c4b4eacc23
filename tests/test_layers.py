"""The layers point one way (README.md, Layout): checked on the import graph of the source tree.

``flightstack`` is the pure core: none of its modules imports a process package or a socket,
process or event-loop module; the exceptions are ``flightstack/cli/``, the composition root of
the `mars` command, which reaches the processes only inside functions (lazily, per subcommand),
and the build of the compiled control step (`BUILD_STEP`), which runs the C compiler once per
machine (``subprocess``, nothing else).
``leader``, ``follower``, ``sim_bridge`` and ``mocap`` import the core and never each other.

Inside the core, the subpackages have a declared order (`CORE_LAYERS`, bottom first): a module may
import its own subpackage and those of lower layers, never a layer beside or above its own.
Nowhere in the tree does a chain of imports lead back to where it started (lazy and
type-checking imports included: a circle is a circle whenever it is walked).

Every checker is run on the real tree and on small trees with one crossed import each, so a check
that could not fail would fail here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.concurrent  # judges nothing on the wall clock

PROCESSES = ("leader", "follower", "sim_bridge", "mocap")
CORE = "flightstack"
COMPOSITION_ROOT = "cli"
# bottom first; a subpackage may import its own layer's package and every lower layer's
CORE_LAYERS: tuple[tuple[str, ...], ...] = (
    ("model", "wire"),
    ("mission", "magnets"),
    ("control", "records", "planning"),
    ("docking",),
    ("runtime",),
    (COMPOSITION_ROOT,),
)
RANK = {name: k for k, layer in enumerate(CORE_LAYERS) for name in layer}
# what the pure core may not use: it has no sockets, processes or event loops of its own
CORE_BANNED = ("socket", "selectors", "subprocess", "multiprocessing", "asyncio", "threading")
BUILD_STEP = "flightstack/control/native/__init__.py"  # may run the compiler: subprocess only


def _imports(tree: ast.Module) -> list[tuple[str, int, bool]]:
    """(dotted module, line, at module level) of every absolute import in a parsed file; for
    ``from a import b`` both ``a`` and ``a.b`` (``b`` may be a submodule)."""
    found = []
    top_level = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        else:
            continue
        found.extend((name, node.lineno, id(node) in top_level) for name in names)
    return found


def _core_part(rel: str) -> str | None:
    """The core subpackage a file belongs to (None: the core's own ``__init__``)."""
    parts = rel.split("/")
    return parts[1] if len(parts) > 2 else None


def layer_violations(root: Path) -> list[str]:
    """Every import under ``root`` that crosses a layer, as 'path:line: what'."""
    bad = []
    for package in (CORE, *PROCESSES):
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            part = _core_part(rel) if package == CORE else None
            seen: set[tuple[str, int]] = set()
            for name, line, module_level in _imports(ast.parse(path.read_text(), rel)):
                top = name.split(".")[0]
                where = f"{rel}:{line}"
                if package != CORE:
                    if top in PROCESSES and top != package and (top, line) not in seen:
                        seen.add((top, line))
                        bad.append(f"{where}: {package} imports the process package {top}")
                    continue
                if (top, line) in seen:
                    continue
                seen.add((top, line))
                if top in PROCESSES and part != COMPOSITION_ROOT:
                    bad.append(f"{where}: the core imports the process package {top}")
                elif top in PROCESSES and module_level:
                    bad.append(f"{where}: the composition root imports {top} at module level "
                               "(only lazily, inside a subcommand)")
                elif top in CORE_BANNED and part != COMPOSITION_ROOT and not (
                        rel == BUILD_STEP and top == "subprocess"):
                    bad.append(f"{where}: the core uses {top}")
                elif top == CORE and "." in name:
                    target = name.split(".")[1]
                    if part is None:
                        bad.append(f"{where}: flightstack/__init__.py imports {target} (it "
                                   "holds only the map of the core)")
                    elif target not in RANK:
                        bad.append(f"{where}: {part} imports flightstack.{target}, which is in "
                                   "no declared layer")
                    elif part not in RANK:
                        bad.append(f"{where}: flightstack/{part} is in no declared layer")
                    elif target != part and RANK[target] >= RANK[part]:
                        bad.append(f"{where}: {part} imports {target}, a layer "
                                   f"{'beside' if RANK[target] == RANK[part] else 'above'} it")
    return bad


def _module_files(root: Path) -> dict[str, Path]:
    mods = {}
    for package in (CORE, *PROCESSES):
        for path in (root / package).rglob("*.py"):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = path
    return mods


def import_circles(root: Path) -> list[list[str]]:
    """Every set of modules that import one another in a circle (strongly connected components
    of the import graph with more than one module, or a module that imports itself)."""
    mods = _module_files(root)
    edges = {m: sorted({name for name, _, _ in _imports(ast.parse(p.read_text()))
                        if name in mods}) for m, p in mods.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    circles = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in edges[v]:
                circles.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return circles


def test_the_source_tree_keeps_its_layers() -> None:
    assert layer_violations(REPO) == []


def test_every_core_subpackage_is_declared_and_says_what_it_may_import() -> None:
    parts = sorted(p.name for p in (REPO / CORE).iterdir()
                   if p.is_dir() and (p / "__init__.py").exists())
    assert parts == sorted(RANK)
    for part in parts:
        doc = ast.get_docstring(ast.parse((REPO / CORE / part / "__init__.py").read_text()))
        assert doc and "import" in doc, f"flightstack/{part}/__init__.py: no role or imports"


def test_no_import_circle_anywhere() -> None:
    assert import_circles(REPO) == []


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for package in (CORE, *PROCESSES):
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    for part in RANK:
        (tmp_path / CORE / part).mkdir()
        (tmp_path / CORE / part / "__init__.py").write_text("")
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    return tmp_path


@pytest.mark.parametrize(("files", "expected"), [
    ({"flightstack/control/flight.py": "from sim_bridge.physics import X\n"},
     "the core imports the process package sim_bridge"),
    ({"flightstack/control/estimation.py": "def f():\n    import leader.app\n"},
     "the core imports the process package leader"),
    ({"flightstack/wire/link.py": "import socket\n"}, "the core uses socket"),
    ({"flightstack/control/apc.py": "import subprocess\n"}, "the core uses subprocess"),
    ({BUILD_STEP: "import socket\n"}, "the core uses socket"),
    ({"flightstack/cli/main.py": "from follower.cli import main\n"}, "only lazily"),
    ({"follower/cli.py": "from leader.cli import read_key\n"},
     "follower imports the process package leader"),
    ({"leader/app.py": "def f():\n    from sim_bridge.closed_loop import RunSpec\n"},
     "leader imports the process package sim_bridge"),
    ({"flightstack/model/config.py": "from flightstack.control.apc import APC\n"},
     "model imports control, a layer above it"),
    ({"flightstack/control/apc.py": "def f():\n    from flightstack.records import plotting\n"},
     "control imports records, a layer beside it"),
    ({"flightstack/mission/missions.py": "from flightstack.docking.pilot import Pilot\n"},
     "mission imports docking, a layer above it"),
    ({"flightstack/docking/pilot.py": "from flightstack.runtime.pacing import Pacer\n"},
     "docking imports runtime, a layer above it"),
    ({"flightstack/runtime/pacing.py": "from flightstack.cli.main import main\n"},
     "runtime imports cli, a layer above it"),
    ({"flightstack/wire/ports.py": "from flightstack.model import config\n"},
     "wire imports model, a layer beside it"),
    ({"flightstack/control/x.py": "from flightstack.utils import y\n"},
     "in no declared layer"),
    ({"flightstack/__init__.py": "from flightstack.model import config\n"},
     "holds only the map of the core"),
])
def test_a_deliberately_crossed_import_is_caught(tmp_path, files, expected) -> None:
    found = layer_violations(_tree(tmp_path, files))
    assert len(found) == 1 and expected in found[0], found


def test_allowed_imports_are_not_flagged(tmp_path) -> None:
    files = {"flightstack/cli/main.py": "import subprocess\nfrom flightstack.docking import x\n"
                                        "def f():\n    from leader.cli import x\n",
             "flightstack/control/flight.py": "from flightstack.model.config import A\n"
                                              "from flightstack.mission import trajectories\n"
                                              "from flightstack.control.apc import APC\n",
             "flightstack/docking/pilot.py": "from flightstack.records.flight_log import L\n",
             "leader/app.py": "from flightstack.control.flight import make_flight_controller\n"
                              "from flightstack.runtime.scheduling import pin_process\n",
             "sim_bridge/server.py": "import socket\nfrom flightstack.runtime import pacing\n",
             BUILD_STEP: "import subprocess\n"}
    assert layer_violations(_tree(tmp_path, files)) == []


def test_a_circle_is_found_wherever_it_closes(tmp_path) -> None:
    files = {"sim_bridge/experiments/__init__.py": "",
             "sim_bridge/experiments/cases.py": "def f():\n"
                                                "    from sim_bridge.experiments import plots\n",
             "sim_bridge/experiments/plots.py": "from typing import TYPE_CHECKING\n"
                                                "if TYPE_CHECKING:\n"
                                                "    from sim_bridge.experiments.cases import C\n",
             "flightstack/model/a.py": "from flightstack.model.b import x\n",
             "flightstack/model/b.py": "from flightstack.model import c\n",
             "flightstack/model/c.py": "import flightstack.model.a\n",
             "flightstack/model/d.py": "from flightstack.model.a import y\n"}
    assert import_circles(_tree(tmp_path, files)) == [
        ["flightstack.model.a", "flightstack.model.b", "flightstack.model.c"],
        ["sim_bridge.experiments.cases", "sim_bridge.experiments.plots"]]
