"""The import rules of the README's layout section, checked on the source (AST, no import).

Every ``import``/``from … import`` of a ``kinlearn`` module anywhere in a file counts,
deferred ones inside functions included:

- a package imports only packages of its own layer or below (LAYERS), and one of its own
  layer only where SAME_LAYER lists it;
- learning code (model, train, execute) and data never import ``kinlearn.robots`` or
  ``kinlearn.drivers`` (simulators and transports reach them only through the HAL registry,
  by name);
- nothing imports ``kinlearn.cli`` but the CLI itself (tools neither);
- torch only in the model kinds' networks and objectives and in train;
- no import cycle between modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: package → layer (imported only downward, README "Layout")
LAYERS = {
    "kinlearn": 0,  # kinlearn/__init__.py: the version
    "kinlearn.errors": 0,
    "kinlearn.fileio": 0,
    "kinlearn.geometry": 1,
    "kinlearn.hal": 2,
    "kinlearn.robots": 3,
    "kinlearn.drivers": 3,
    "kinlearn.calibration": 3,
    "kinlearn.data": 4,
    "kinlearn.model": 5,
    "kinlearn.collect": 6,
    "kinlearn.train": 6,
    "kinlearn.execute": 6,
    "kinlearn.cli": 7,
}
#: same-layer imports between different packages that are allowed (importer, imported)
SAME_LAYER: set[tuple[str, str]] = set()
NO_SIMULATORS = ("kinlearn.data", "kinlearn.model", "kinlearn.train", "kinlearn.execute")
TORCH_ALLOWED = ("kinlearn.train.",)
TORCH_MODULE_NAMES = ("net", "cell", "objective")  # kinlearn.model.<kind>.<one of these>

ROOTS = {"kinlearn": "kinlearn", "robots": "kinlearn.robots", "drivers": "kinlearn.drivers",
         "calibration": "kinlearn.calibration"}  # fmt: skip


def _modules() -> dict[str, Path]:
    out = {}
    for folder, package in ROOTS.items():
        for path in sorted((REPO / folder).rglob("*.py")):
            rel = path.relative_to(REPO / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = path
    return out


MODULES = _modules()


def _imports(module: str, path: Path) -> set[str]:
    """Absolute names of the modules ``module`` imports (``from a import b``: ``a.b`` if
    that is a module, else ``a``)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".")
                anchor = anchor if is_pkg else anchor[:-1]
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            for a in node.names:
                full = f"{base}.{a.name}"
                found.add(full if full in MODULES else base)
    return found


GRAPH = {m: _imports(m, p) for m, p in MODULES.items()}


def package_of(module: str) -> str:
    """The LAYERS entry a module belongs to (the longest matching prefix)."""
    best = None
    for pkg in LAYERS:
        if (module == pkg or module.startswith(pkg + ".")) and (
            best is None or len(pkg) > len(best)
        ):
            best = pkg
    assert best is not None, module
    return best


def _kinlearn(names):
    return {n for n in names if n == "kinlearn" or n.startswith("kinlearn.")}


def package_of_safe(name: str) -> str | None:
    return package_of(name) if name == "kinlearn" or name.startswith("kinlearn.") else None


def test_the_tables_cover_every_module():
    for m in MODULES:
        package_of(m)
    assert len(MODULES) > 80  # the walk found the source


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_only_downward(module):
    own = package_of(module)
    for name in sorted(_kinlearn(GRAPH[module])):
        other = package_of(name)
        if other == own:
            continue
        if LAYERS[other] > LAYERS[own]:
            pytest.fail(
                f"{module} imports {name}: {other} (layer {LAYERS[other]}) is above "
                f"{own} (layer {LAYERS[own]})"
            )
        if LAYERS[other] == LAYERS[own] and (own, other) not in SAME_LAYER:
            pytest.fail(f"{module} imports {name}: {own} and {other} share layer {LAYERS[own]}")


def test_learning_code_never_imports_a_simulator_or_transport():
    bad = [
        (m, n)
        for m in MODULES
        if package_of(m) in NO_SIMULATORS
        for n in _kinlearn(GRAPH[m])
        if package_of(n) in ("kinlearn.robots", "kinlearn.drivers")
    ]
    assert not bad, bad


def test_nothing_imports_the_cli():
    bad = [(m, n) for m in MODULES if package_of(m) != "kinlearn.cli"
           for n in GRAPH[m] if package_of_safe(n) == "kinlearn.cli"]  # fmt: skip
    for path in sorted((REPO / "tools").glob("*.py")):
        if any(
            n == "kinlearn.cli" or n.startswith("kinlearn.cli.")
            for n in _imports("tools." + path.stem, path)
        ):
            bad.append((str(path.relative_to(REPO)), "kinlearn.cli"))
    assert not bad, bad


def test_torch_only_in_networks_objectives_and_training():
    for m, names in GRAPH.items():
        if not any(n == "torch" or n.startswith("torch.") for n in names):
            continue
        parts = m.split(".")
        in_kind = len(parts) == 4 and parts[1] == "model" and parts[3] in TORCH_MODULE_NAMES
        assert in_kind or m.startswith(TORCH_ALLOWED), f"{m} imports torch"


def test_no_import_cycles():
    graph = {m: {n for n in GRAPH[m] if n in MODULES and n != m} for m in MODULES}
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    stack: list[str] = []
    cycles = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                cycles.append(stack[stack.index(n) :] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert not cycles, cycles
