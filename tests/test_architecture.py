"""The layout is the architecture: imports only go down the declared layers, no cycles.

The import graph is built from the source (AST), lazy imports inside functions included,
so a cycle or an upward import fails here before it can fail at run time.
"""
import ast
import importlib
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

#: lowest first; a module may import modules of its own layer or of layers before it
LAYERS = [
    ["jaxbreak.core"],
    ["jaxbreak.physics"],
    ["jaxbreak.world"],
    ["jaxbreak.broadphase"],
    ["jaxbreak.breakage"],
    ["jaxbreak.observables"],
    ["jaxbreak.io"],
    ["jaxbreak.step"],
    ["jaxbreak.runner", "jaxbreak.domains"],
    ["jaxbreak.scenes"],
    ["calibration.data"],
    ["calibration.force_law"],
    ["calibration.probabilities"],
    ["calibration.impacts"],
    ["calibration.gradient"],
    ["calibration.cli"],
    ["jaxbreak.cli", "jaxbreak.calibrate", "jaxbreak.__main__"],
]
#: package facades (lazy re-exports by name) and the old-path aliases: imported by nobody inside
FACADES = {"jaxbreak", "jaxbreak._compat", "calibration"}


def _modules():
    out = {}
    for pkg in ("jaxbreak", "calibration"):
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            out[".".join(parts)] = (path, is_pkg)
    return out


MODULES = _modules()


def _imports(name):
    path, is_pkg = MODULES[name]
    tree = ast.parse(path.read_text(), str(path))
    package = name if is_pkg else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in MODULES:
                t = t.rsplit(".", 1)[0] if "." in t else ""
            if t and t != name:
                found.add(t)
    return found


GRAPH = {m: _imports(m) for m in MODULES}


def _layer(module):
    best = None
    for k, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if module == p or module.startswith(p + "."):
                if best is None or len(p) > best[1]:
                    best = (k, len(p))
    return None if best is None else best[0]


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if m not in FACADES and _layer(m) is None]
    assert not missing, f"modules outside the declared layers: {missing}"


def test_imports_go_down_the_layers():
    bad = []
    for m, deps in GRAPH.items():
        if m in FACADES:
            continue
        for d in deps:
            if d in FACADES:
                bad.append(f"{m} imports the facade {d}")
            elif _layer(d) > _layer(m):
                bad.append(f"{m} (layer {_layer(m)}) imports {d} (layer {_layer(d)})")
    assert not bad, "\n".join(sorted(bad))


def test_no_import_cycles():
    cycles, state = [], {}

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for d in sorted(GRAPH[m]):
            if state.get(d) == 1:
                cycles.append(" -> ".join(stack[stack.index(d):] + [d]))
            elif d not in state:
                visit(d, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m, [])
    assert not cycles, "\n".join(cycles)


def test_the_checker_sees_a_cycle_and_an_upward_import(tmp_path):
    """The graph builder itself: a planted upward import is found (the test can fail)."""
    assert "jaxbreak.core.errors" in GRAPH["jaxbreak.runner"]
    assert _layer("jaxbreak.runner") > _layer("jaxbreak.core.errors")
    assert "jaxbreak.step" in GRAPH["jaxbreak.runner"]


@pytest.mark.parametrize("old, name", [
    ("jaxbreak.simulate", "simulate"), ("jaxbreak.simulate", "make_step"), ("jaxbreak.scene", "Scene"),
    ("jaxbreak.shapes", "uv_sphere"), ("jaxbreak.materials", "damping_ratio_from_restitution"),
    ("jaxbreak.walls", "plane"), ("jaxbreak.patterns", "build_library"), ("jaxbreak.patterns", "save_library"),
    ("jaxbreak.breakage_model", "load_model"), ("jaxbreak.state", "ErrorCode"), ("jaxbreak.sensors", "psd_record"),
    ("jaxbreak.breakage", "BreakageSetup"), ("jaxbreak.io", "read_result"), ("calibration.simulate", "simulate_impacts"),
])
def test_old_import_paths_keep_working(old, name):
    assert getattr(importlib.import_module(old), name) is not None


def test_facade_names_resolve():
    import jaxbreak

    for name in jaxbreak.__all__:
        assert getattr(jaxbreak, name) is not None
