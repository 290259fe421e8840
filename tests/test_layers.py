"""The package's modules import only downward, and no two modules import each other.

Every ``import`` of every module is read from its source (``ast``: module level, function level,
``TYPE_CHECKING`` blocks alike), so a lazy import inside a function counts as much as one at the
top. Layers, lowest first (docs/architecture.md)::

    utils -> data (envs, data, replay) -> world_model -> agents -> training -> experiments -> cli

A module may import its own layer or any layer below it, never one above; and the module graph has
no cycle (within a layer either).
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Dict, Iterator, List, Set, Tuple

PACKAGE = Path(__file__).resolve().parents[1] / "dreamer_sac"

# (layer, module prefixes), lowest first; the longest matching prefix decides.
LAYERS: List[Tuple[str, Tuple[str, ...]]] = [
    ("utils", ("dreamer_sac.utils", "dreamer_sac.config")),
    ("data", ("dreamer_sac.envs", "dreamer_sac.data", "dreamer_sac.replay")),
    ("world_model", ("dreamer_sac.world_model",)),
    ("agents", ("dreamer_sac.agents",)),
    # presets.py assembles the whole Config tree, TrainConfig included: it is the training layer's
    ("training", ("dreamer_sac.training", "dreamer_sac.presets")),
    ("experiments", ("dreamer_sac.experiments",)),
    # the package itself is the public API facade over every layer (docs/api.md)
    ("cli", ("dreamer_sac.cli", "dreamer_sac.commands", "dreamer_sac.envcheck", "dreamer_sac")),
]

# (importer, imported, reason): explicit exceptions to the rules. Keep this empty if you can.
ALLOWED: List[Tuple[str, str, str]] = []


def module_files() -> Dict[str, Path]:
    mods = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = path
    return mods


def imported_modules(name: str, path: Path, known: Set[str]) -> Iterator[str]:
    """The package modules ``name`` imports; ``from pkg import sub`` counts as importing ``pkg.sub``."""
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                prefix = package[:len(package) - node.level + 1]
                base = ".".join(prefix + ([node.module] if node.module else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # import a.b.c of a module a.b: the module a.b
                target = target.rpartition(".")[0]
            if target and target != name:
                yield target


def layer_of(module: str) -> int:
    best, rank = -1, None
    for i, (_layer, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank is not None, f"{module} is in no layer: add it to LAYERS in tests/test_layers.py"
    return rank


def import_graph() -> Dict[str, Set[str]]:
    mods = module_files()
    allowed = {(a, b) for a, b, _why in ALLOWED}
    return {name: {t for t in imported_modules(name, path, set(mods)) if (name, t) not in allowed}
            for name, path in mods.items()}


def find_cycle(graph: Dict[str, Set[str]]) -> List[str]:
    """One import cycle as a path [a, b, ..., a], or [] when the graph is acyclic."""
    state: Dict[str, int] = {}  # 1 = on the stack, 2 = done
    stack: List[str] = []

    def visit(node: str) -> List[str]:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return []

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return []


def test_every_module_is_in_a_layer():
    for name in module_files():
        layer_of(name)


def test_no_module_imports_a_higher_layer():
    upward = [f"{a} ({LAYERS[layer_of(a)][0]}) imports {b} ({LAYERS[layer_of(b)][0]})"
              for a, targets in sorted(import_graph().items()) for b in sorted(targets) if layer_of(b) > layer_of(a)]
    assert not upward, "upward imports:\n" + "\n".join(upward)


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def test_the_checks_see_function_level_and_relative_imports_and_cycles(tmp_path):
    source = ("from typing import TYPE_CHECKING\nfrom . import networks\nif TYPE_CHECKING:\n"
              "    from ..agents.base import Agent\n"
              "def f():\n    from dreamer_sac.training.loop import Trainer\n    import dreamer_sac.utils.guards\n")
    path = tmp_path / "probe.py"
    path.write_text(source)
    known = set(module_files())
    found = set(imported_modules("dreamer_sac.world_model.probe", path, known))
    assert found == {"dreamer_sac.world_model.networks", "dreamer_sac.agents.base", "dreamer_sac.training.loop",
                     "dreamer_sac.utils.guards"}
    assert layer_of("dreamer_sac.training.loop") > layer_of("dreamer_sac.world_model.probe")
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) == []


def test_no_package_module_is_over_450_lines():
    """The architecture's limit: a module past it is split along its seams (docs/architecture.md)."""
    from pathlib import Path

    package = Path(__file__).resolve().parents[1] / "dreamer_sac"
    long = {str(p.relative_to(package)): n for p in package.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > 450}
    assert not long, f"modules over 450 lines: {long}"
