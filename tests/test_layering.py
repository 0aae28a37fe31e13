"""The layering rule, held by a test.

controller/ imports no other folder; plant/ imports only controller; network's protocol
modules (every module of network/ outside the application shell) import only controller and
plant; recordings/ imports controller, plant and network's protocol modules; the application
shell (network/cli/, network/nodes/, network/bench/, network/launcher.py) may import anything,
and is the one place that imports recordings (the one upward edge). The four folders'
``__init__`` modules are the public API (``controller.load_scenario``, ``plant.simulate``, ...):
each forwards, on first use, to the shell's :mod:`network.api`, so they belong to the shell
(and to no core). No import cycle among files, and the pure core imports no plotting,
networking, recording or progress-bar library.

The import graph is read with :mod:`ast`, so every ``import`` and ``from ... import`` counts,
function-local ones included (a lazy import is still a dependency). ``from pkg import name``
is an edge to ``pkg.name`` when that is a module, else to ``pkg``.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("controller", "plant", "network", "recordings")

# The application shell: may import anything (the one place that imports recordings).
SHELL_PACKAGES = ("network.cli", "network.nodes", "network.bench", "network.sweeps")
SHELL_MODULES = ("network.launcher", "network.play", "network.api")
# The public API: each folder's __init__ (lazy forwards to network.api).
API_MODULES = PACKAGES

# Layer -> the layers it may import. "network" is network's protocol modules.
ALLOWED = {
    "controller": {"controller"},
    "plant": {"controller", "plant"},
    "network": {"controller", "plant", "network"},
    "recordings": {"controller", "plant", "network", "recordings"},
    "shell": {"controller", "plant", "network", "recordings", "shell"},
}

# The pure core: no I/O libraries, directly or through another module of the project.
CORE_PACKAGES = ("controller", "plant")
CORE_MODULES = (
    "network.messages", "network.keys", "network.shim", "network.virtual",
    "recordings.metrics", "recordings.analysis", "recordings.run_counts", "recordings.run_data", "recordings.verify",
    "recordings.run_columns", "recordings.run_messages", "recordings.run_telemetry", "recordings.trajectory_messages",
)
FORBIDDEN_IN_CORE = ("matplotlib", "zenoh", "mcap", "rerun", "tqdm")


@dataclass
class ImportGraph:
    """The imports of a set of packages.

    Attributes
    ----------
    internal : dict of str to set of str
        Module -> the project's modules it imports.
    external : dict of str to set of str
        Module -> the top-level names of the other packages it imports.
    lines : dict of (str, str) to int
        (module, imported name) -> the line of the first such import, for the messages.
    """

    internal: dict[str, set[str]] = field(default_factory=dict)
    external: dict[str, set[str]] = field(default_factory=dict)
    lines: dict[tuple[str, str], int] = field(default_factory=dict)


def module_files(root: Path, packages: tuple[str, ...]) -> dict[str, Path]:
    """Dotted module name -> file, for every ``.py`` file under ``root/<package>``."""
    out: dict[str, Path] = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def _imported_names(tree: ast.AST, module: str, is_package: bool, modules: set[str]):
    """(dotted name, line) of every import in ``tree``, resolved to a module where one exists."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                if node.module:
                    base.append(node.module)
                source = ".".join(base)
            else:
                source = node.module or ""
            for alias in node.names:
                sub = f"{source}.{alias.name}"
                yield (sub if sub in modules else source), node.lineno


def build_graph(root: Path, packages: tuple[str, ...] = PACKAGES) -> ImportGraph:
    """The import graph of ``packages`` (folders under ``root``)."""
    files = module_files(root, packages)
    modules = set(files)
    graph = ImportGraph()
    for module, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        internal, external = set(), set()
        for name, line in _imported_names(tree, module, path.name == "__init__.py", modules):
            if name.split(".")[0] in packages:
                # `import a.b.c` of a name that is not a module (an attribute) -> its module
                while name not in modules and "." in name:
                    name = name.rpartition(".")[0]
                if name == module:
                    continue
                internal.add(name)
            else:
                name = name.split(".")[0]
                external.add(name)
            graph.lines.setdefault((module, name), line)
        graph.internal[module], graph.external[module] = internal, external
    return graph


def layer(module: str) -> str:
    """The layer of a module: its top folder, with network split into protocol and shell."""
    if module in SHELL_MODULES or module in API_MODULES or any(module == p or module.startswith(p + ".")
                                                               for p in SHELL_PACKAGES):
        return "shell"
    return module.split(".")[0]


def find_cycle(graph: ImportGraph) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None (iterative depth-first search)."""
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    for start in sorted(graph.internal):
        if state.get(start):
            continue
        stack = [(start, iter(sorted(graph.internal[start])))]
        path = [start]
        state[start] = 1
        while stack:
            node, children = stack[-1]
            for child in children:
                if state.get(child) == 1:
                    return path[path.index(child):] + [child]
                if not state.get(child) and child in graph.internal:
                    state[child] = 1
                    path.append(child)
                    stack.append((child, iter(sorted(graph.internal[child]))))
                    break
            else:
                state[node] = 2
                path.pop()
                stack.pop()
    return None


def upward_edges(graph: ImportGraph) -> list[str]:
    """Every import that breaks the folder rule, as ``"a -> b (line n)"``."""
    bad = []
    for module, targets in sorted(graph.internal.items()):
        for target in sorted(targets):
            if layer(target) not in ALLOWED[layer(module)]:
                bad.append(f"{module} -> {target} (line {graph.lines[(module, target)]})")
    return bad


def is_core(module: str) -> bool:
    """Whether ``module`` belongs to the pure core."""
    if module in API_MODULES:
        return False
    return module.split(".")[0] in CORE_PACKAGES or module in CORE_MODULES


def core_io_imports(graph: ImportGraph) -> list[str]:
    """Every direct import of a forbidden library by a core module, as ``"a -> lib (line n)"``."""
    bad = []
    for module in sorted(m for m in graph.external if is_core(m)):
        for lib in sorted(graph.external[module] & set(FORBIDDEN_IN_CORE)):
            bad.append(f"{module} -> {lib} (line {graph.lines[(module, lib)]})")
    return bad


def core_io_reach(graph: ImportGraph) -> list[str]:
    """Core modules that reach a forbidden library through other modules, with the chain."""
    bad = []
    for module in sorted(m for m in graph.internal if is_core(m)):
        seen, frontier = {module: [module]}, [module]
        while frontier:
            nxt = []
            for m in frontier:
                for t in sorted(graph.internal.get(m, ())):
                    if t not in seen:
                        seen[t] = seen[m] + [t]
                        nxt.append(t)
            frontier = nxt
        for m, chain in sorted(seen.items()):
            libs = graph.external.get(m, set()) & set(FORBIDDEN_IN_CORE)
            if m != module and libs:
                bad.append(f"{' -> '.join(chain)} -> {', '.join(sorted(libs))}")
    return bad


@pytest.fixture(scope="module")
def graph() -> ImportGraph:
    return build_graph(ROOT)


def test_the_graph_sees_every_package(graph):
    assert {m.split(".")[0] for m in graph.internal} == set(PACKAGES)
    assert "network.launcher" in graph.internal and "controller.polytope" in graph.internal


def test_no_import_cycle_between_files(graph):
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_core_imports_no_io_library(graph):
    assert core_io_imports(graph) == []


def test_the_core_reaches_no_io_library_through_other_modules(graph):
    assert core_io_reach(graph) == []


def test_imports_follow_the_folder_rule(graph):
    assert upward_edges(graph) == []


# --- each rule fails when it should, on a synthetic project --------------------------------


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    for pkg in PACKAGES:
        for d in [root / pkg, *(p for p in (root / pkg).rglob("*") if p.is_dir())]:
            (d / "__init__.py").touch()


CLEAN = {
    "controller/sets.py": "import numpy as np\n",
    "controller/design.py": "from controller import sets\nfrom .sets import np\n",
    "plant/loop.py": "from controller.design import sets\n",
    "network/messages.py": "import json\nfrom plant import loop\n",
    "recordings/analysis.py": "from network.messages import json\n",
    "recordings/mcap_io.py": "import mcap\n",
    "network/launcher.py": "import zenoh\nfrom recordings import analysis, mcap_io\n",
    "network/cli/main.py": "import matplotlib.pyplot\nfrom .. import launcher\n",
}


def test_a_clean_synthetic_project_passes(tmp_path):
    _write(tmp_path, CLEAN)
    g = build_graph(tmp_path)
    assert g.internal["controller.design"] == {"controller.sets"}
    assert g.internal["network.cli.main"] == {"network.launcher"}
    assert g.internal["network.launcher"] == {"recordings.analysis", "recordings.mcap_io"}
    assert find_cycle(g) is None and upward_edges(g) == []
    assert core_io_imports(g) == [] and core_io_reach(g) == []


def test_a_cycle_through_a_function_local_import_is_found(tmp_path):
    _write(tmp_path, {**CLEAN, "controller/sets.py": "def hull():\n    from controller.design import sets\n"})
    assert find_cycle(build_graph(tmp_path)) == ["controller.design", "controller.sets", "controller.design"]


def test_an_io_library_in_a_core_module_is_found(tmp_path):
    _write(tmp_path, {**CLEAN, "plant/loop.py": "def show():\n    import matplotlib.pyplot as plt\n",
                      "recordings/analysis.py": "from recordings import mcap_io\n"})
    g = build_graph(tmp_path)
    assert core_io_imports(g) == ["plant.loop -> matplotlib (line 2)"]
    assert core_io_reach(g) == ["network.messages -> plant.loop -> matplotlib",
                                "recordings.analysis -> recordings.mcap_io -> mcap"]


def test_an_upward_edge_is_found(tmp_path):
    _write(tmp_path, {**CLEAN, "controller/design.py": "from plant.loop import x\n",
                      "network/messages.py": "from network.cli import main\nimport recordings.analysis\n"})
    assert upward_edges(build_graph(tmp_path)) == [
        "controller.design -> plant.loop (line 1)",
        "network.messages -> network.cli.main (line 1)",
        "network.messages -> recordings.analysis (line 2)",
    ]
