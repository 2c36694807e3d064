"""The layout shows the parts: layers import only downward, the simulated cell has no import circle, and a
leading underscore means private (no module imports another's ``_name``). Read from the sources (AST), so a
lazy import inside a function counts as much as one at the top."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("pbvic", "sim_backend", "drivers", "tests")


def _modules(*tops: str):
    for top in tops:
        for path in sorted((ROOT / top).rglob("*.py")):
            yield path, ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def _imports(path: Path):
    """(line, imported module, names, at module level) of every import in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    top = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, (), id(node) in top
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.lineno, node.module, tuple(a.name for a in node.names), id(node) in top


def _under(module: str, *prefixes: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


#: what each layer may not import, lazily or not: the runtime sits on top of the wire, the devices and the
#: simulated cell, never below them
LOWER = ("pbvic.wire", "pbvic.estimation", "pbvic.control", "pbvic.vision", "pbvic.config", "pbvic.telemetry",
         "pbvic.types", "pbvic.spatial", "pbvic.objects", "pbvic.shapes", "pbvic.interfaces", "pbvic.devices",
         "pbvic.kinematics", "pbvic.stats", "pbvic.netaddr", "drivers", "sim_backend")


def test_lower_layers_never_import_the_runtime_or_the_commands():
    bad = [f"{mod}:{line} imports {target}"
           for path, mod in _modules("pbvic", "sim_backend", "drivers") if _under(mod, *LOWER)
           for line, target, _, _ in _imports(path) if _under(target, "pbvic.runtime", "pbvic.sim", "pbvic.cli")]
    assert not bad, "\n".join(bad)


def test_the_wire_imports_no_driver_and_no_simulation():
    bad = [f"{mod}:{line} imports {target}" for path, mod in _modules("pbvic/wire")
           for line, target, _, _ in _imports(path) if _under(target, "drivers", "sim_backend")]
    assert not bad, "\n".join(bad)


def test_pbvic_imports_drivers_and_the_simulation_only_lazily():
    """DESIGN.md "Composition": importing pbvic loads no driver and no MuJoCo."""
    bad = [f"{mod}:{line} imports {target} at module level"
           for path, mod in _modules("pbvic")
           for line, target, _, top in _imports(path) if top and _under(target, "drivers", "sim_backend")]
    assert not bad, "\n".join(bad)


def test_the_simulated_cell_has_no_import_circle():
    graph = {mod: {t for _, t, _, _ in _imports(path) if _under(t, "sim_backend") and t != mod}
             for path, mod in _modules("sim_backend")}

    def reaches(a, b, seen=()):
        return any(n == b or (n not in seen and reaches(n, b, (*seen, n))) for n in graph.get(a, ()))

    circles = sorted(f"{a} <-> {b}" for a in graph for b in graph[a] if a < b and reaches(b, a))
    assert not circles, circles


def test_no_module_imports_another_modules_private_names():
    bad = []
    for path, mod in _modules(*OURS):
        for line, target, names, _ in _imports(path):
            if target.split(".")[0] not in OURS or target == mod:
                continue
            bad += [f"{mod}:{line} imports {target}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("package", ["pbvic/wire", "pbvic/runtime/stack", "pbvic/runtime/processes",
                                     "pbvic/runtime/service"])
def test_each_part_says_what_it_holds(package):
    doc = ast.get_docstring(ast.parse((ROOT / package / "__init__.py").read_text()))
    assert doc, package
    listed = [p.stem for p in (ROOT / package).glob("*.py") if p.stem != "__init__" and not p.stem.startswith("bench")]
    missing = [m for m in listed if f"``{m}``" not in doc and m not in doc]
    assert not missing, f"{package}/__init__.py does not name {missing}"
