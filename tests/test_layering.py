"""The layering of DESIGN.md, checked on what each package really imports."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT

ALLOWED = {
    "rig": {"torch": False, "i2j": False, "estimation": False, "controller": False},
    "estimation": {"torch": False, "cv2": False, "rig": False, "i2j": False, "controller": False, "rerun": False},
    "i2j": {"controller": False, "estimation": False},
}


def _loaded_after_import(pkg: str) -> set[str]:
    code = f"import sys, {pkg}; print('\\n'.join(sorted(m.split('.')[0] for m in sys.modules)))"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    return set(r.stdout.split())


def test_import_rig_loads_no_torch():
    assert "torch" not in _loaded_after_import("rig")


def test_import_estimation_loads_neither_torch_nor_cv2():
    loaded = _loaded_after_import("estimation")
    assert "torch" not in loaded and "cv2" not in loaded


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_static_imports_follow_the_layers(pkg):
    bad = []
    for path in (ROOT / pkg).rglob("*.py"):
        if pkg == "i2j" and "cli" in path.relative_to(ROOT / pkg).parts[:1]:
            continue  # the command-line layer may import everything, lazily
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            for n in names:
                if ALLOWED[pkg].get(n.split(".")[0]) is False:
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {n}")
    assert not bad, "\n".join(bad)


# ------------------------------------------------------------------------------------------
# No import circles, function-level imports included; the runtime path imports no training code.

PACKAGES = ("i2j", "controller", "estimation", "rig")
#: Circles allowed among the project's modules: none.
KNOWN_CIRCLES: tuple[set[str], ...] = ()


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules ``name`` imports anywhere in its file (a package's ``__init__`` where
    the import names the package, the submodule where it names one)."""
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                pkg = pkg[: len(pkg) - (node.level - 1)]
                base = ".".join(pkg + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        out |= {t for t in targets if t in modules and t != name}
    return out


def _circles(graph: dict[str, set[str]]) -> list[set[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, comps = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return comps


def _graph() -> dict[str, set[str]]:
    modules = _modules()
    return {m: _imports(m, p, modules) for m, p in modules.items()}


def test_the_circle_finder_finds_a_circle():
    assert _circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [{"a", "b", "c"}]
    assert _circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles():
    circles = _circles(_graph())
    unknown = [sorted(c) for c in circles if not any(c <= k for k in KNOWN_CIRCLES)]
    assert not unknown, "import circles:\n" + "\n".join(" → ".join(c) for c in unknown)


def test_the_runtime_path_imports_no_training_code():
    graph = _graph()
    banned = ("i2j.learn", "i2j.evaluate", "i2j.cli", "controller", "estimation")
    seen, todo = set(), [m for m in graph if m == "i2j.sensor" or m.startswith("i2j.sensor.")]
    bad = []
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        for n in graph[m]:
            if any(n == b or n.startswith(b + ".") for b in banned):
                bad.append(f"{m} imports {n}")
            todo.append(n)
    assert not bad, "\n".join(bad)


def test_import_i2j_is_light():
    loaded = _loaded_after_import("i2j")
    assert "torch" not in loaded and "numpy" not in loaded
    r = subprocess.run([sys.executable, "-c", "from i2j import JointSensor; print(JointSensor.__module__)"],
                       capture_output=True, text=True, cwd=ROOT, check=True)
    assert r.stdout.strip() == "i2j.sensor.joint_sensor"


def test_the_library_packages_hold_no_command_line():
    bad = []
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            if path.is_relative_to(ROOT / "i2j" / "cli"):
                continue
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import) and any(a.name == "argparse" for a in node.names):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} imports argparse")
                elif isinstance(node, ast.FunctionDef) and (node.name == "cli" or node.name.startswith("cli_")):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} defines {node.name}()")
    assert not bad, "the command line lives in i2j/cli/:\n" + "\n".join(bad)


def test_nothing_imports_the_command_line():
    graph = _graph()
    bad = [f"{m} imports {n}" for m, ns in graph.items() if not (m == "i2j.cli" or m.startswith("i2j.cli.") or m == "i2j.__main__")
           for n in ns if n == "i2j.cli" or n.startswith("i2j.cli.")]
    assert not bad, "\n".join(bad)
