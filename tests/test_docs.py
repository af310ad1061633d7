"""The docs name only module paths that exist: every dotted ``i2j.…`` / ``controller.…`` /
``rig.…`` / ``estimation.…`` name in an inline code span of README.md or docs/*.md (not
docs/journal/, which is history) imports, its trailing parts being attributes of the module."""

from __future__ import annotations

import importlib
import re

import pytest

from conftest import ROOT

PACKAGES = ("i2j", "controller", "rig", "estimation")
SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
NAME = re.compile(r"(?<![\w.])(?:%s)(?:\.[A-Za-z_]\w*)+" % "|".join(PACKAGES))
#: Endings that make a dotted name a file (``rig.toml``), not a module path.
FILE_SUFFIXES = {"toml", "json", "csv", "npz", "pt", "onnx", "rrd", "md", "py", "png", "txt", "sh"}
#: Dotted names in the docs that are expressions on an object, not module paths.
NOT_MODULE_PATHS = {"rig.clock.now"}  # an open rig's clock (docs/hardware.md)


def _pages() -> list:
    return [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))


def dotted_names(text: str) -> set[str]:
    """The dotted project names in ``text``'s inline code spans."""
    names = {m.group(0) for span in SPAN.findall(text) for m in NAME.finditer(span)}
    return {n for n in names if n.rsplit(".", 1)[-1] not in FILE_SUFFIXES and n not in NOT_MODULE_PATHS}


def resolves(name: str) -> bool:
    """True where the longest importable prefix of ``name`` is a module of the project and the
    rest are attributes of it, one inside the other."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ModuleNotFoundError as e:
            if e.name is not None and not ".".join(parts[:k]).startswith(e.name):
                raise  # the module exists but imports something missing: a real failure
            continue
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def test_the_scan_finds_names_and_tells_a_missing_one():
    assert dotted_names("see `i2j.learn.presets.PRESETS` and `from i2j import x` and ``rig.load`` `--rig rig.toml`") == {
        "i2j.learn.presets.PRESETS"}
    assert resolves("i2j.learn.presets.PRESETS") and resolves("controller.loop_parts.loop_filter")
    assert not resolves("i2j.train") and not resolves("i2j.learn.presets.NO_SUCH_TABLE")


@pytest.mark.parametrize("page", _pages(), ids=lambda p: p.name)
def test_docs_name_only_module_paths_that_exist(page):
    missing = sorted(n for n in dotted_names(page.read_text()) if not resolves(n))
    assert not missing, f"{page.name} names module paths that do not exist: {missing}"
