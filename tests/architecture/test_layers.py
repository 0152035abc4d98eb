"""The layers the README's architecture section draws, kept by reading every import.

Every ``import`` and ``from ... import`` of the rig's packages counts, also those inside functions
and under ``TYPE_CHECKING``: an import hidden in a function is still an arrow.
"""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# Bottom (0) to top. A package imports only packages of a lower rank; packages of one rank never
# import each other. The rule and the picture are in the README ("Layers").
LAYERS: dict[str, int] = {
    "runtime": 0,        # process loop, clock, control plane, run config, scenario model, errors
    "transport": 1,      # the wire: codecs, sockets, link ends
    "virtual_env": 2,    # the world process and the world's geometry and frame transform
    "plant": 3,          # the plant process and the vehicle model
    "recorder": 3,       # the recorder process
    "gnss_replayer": 3,  # the GNSS replayer process (VVE replay)
    "gnss_bridge": 3,    # the GNSS bridge process (VVE live)
    "ecu": 4,            # the ECU process, its controllers and the training of its agents
    "rig": 5,            # the application: CLI, supervisor, sweep, catalogue, report
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path, module: str) -> list[tuple[str, int]]:
    """(imported module, line) for every import of one of the rig's packages in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            # "from pkg import module" imports the module pkg.module
            targets = [target] + [f"{target}.{a.name}" for a in node.names]
        else:
            continue
        out += [(t, node.lineno) for t in targets if t.split(".")[0] in LAYERS]
    return out


def _graph() -> dict[str, list[tuple[str, int]]]:
    files = {}
    for pkg in LAYERS:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            files[_module_name(path)] = path
    graph = {}
    for mod, path in files.items():
        graph[mod] = [(t, line) for t, line in _imports(path, mod) if t in files and t != mod]
    return graph


GRAPH = _graph()


def test_every_package_is_in_a_layer():
    top = {p.name for p in ROOT.iterdir() if (p / "__init__.py").is_file() and p.name not in ("tests", "benchmarks")}
    assert top == set(LAYERS), f"packages without a layer: {sorted(top - set(LAYERS))}"


def test_no_import_points_up_or_sideways():
    bad = []
    for mod, targets in GRAPH.items():
        src = mod.split(".")[0]
        for target, line in targets:
            dst = target.split(".")[0]
            if src != dst and LAYERS[dst] >= LAYERS[src]:
                bad.append(f"{mod}:{line} imports {target} ({src} is layer {LAYERS[src]}, {dst} layer {LAYERS[dst]})")
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def _cycle() -> list[str] | None:
    """One import cycle among the rig's modules, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(mod: str) -> list[str] | None:
        state[mod] = 1
        stack.append(mod)
        for target, _line in GRAPH.get(mod, []):
            # importing a.b.c also imports the packages a and a.b; those edges are not the
            # module's own choice, so only the named module counts
            if state.get(target) == 1:
                return stack[stack.index(target):] + [target]
            if target not in state:
                found = visit(target)
                if found:
                    return found
        stack.pop()
        state[mod] = 2
        return None

    for mod in GRAPH:
        if mod not in state:
            found = visit(mod)
            if found:
                return found
    return None


def test_no_import_cycle():
    cycle = _cycle()
    assert cycle is None, "import cycle: " + " -> ".join(cycle)
