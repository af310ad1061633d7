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
        if pkg == "i2j" and path.name == "cli.py":
            continue  # the command-line face may import everything, lazily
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
