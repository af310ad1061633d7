"""A rig file with a wrong type anywhere: one line on stderr naming the file and the key, exit 2.

The bad files are generated: every value of a good rig file (and every table) is replaced in turn
by a value of each other TOML type, written out as TOML and checked through the command line
(``i2j rig check --rig BAD.toml``): in-process for all of them, and as a real subprocess for a few.
"""

import datetime
import os
import subprocess
import sys
from pathlib import Path

import pytest

from i2j.cli import main

ROOT = Path(__file__).resolve().parents[1]

GOOD = {
    "camera": {"source": "sim", "width": 480, "height": 330, "fps": 30.0},
    "joint": [
        {"name": "b", "servo": "sim", "id": 1, "model": "ax-12a", "baudrate": 1000000, "rad_per_tick": 0.005113,
         "zero_tick": 512, "min": -2.0, "max": 2.0, "port": "", "offset": 0.1, "gain": 1.05, "backlash": 0.1,
         "deadband": 0.02, "tau": 0.06, "max_speed": 6.0, "dead_time": 0.01, "drop": 0.0},
        {"name": "a", "servo": "sim", "min": -8.0, "max": 8.0},
    ],
}
#: one value of each TOML type
KINDS = {"int": 3, "float": 2.5, "str": "x", "bool": True, "array": [1, 2], "table": {"k": 1},
         "datetime": datetime.datetime(2026, 1, 2, 3, 4, 5)}
#: types a key accepts besides its own (a float key takes an integer; the camera source a device
#: index or a video file)
ALSO = {"float": {"int"}, "source": {"int", "str"}}


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v + '"'
    if isinstance(v, datetime.datetime):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    return "{" + ", ".join(f"{k} = {_toml(x)}" for k, x in v.items()) + "}"


def dumps(d: dict) -> str:
    """A rig dict as TOML: tables as [name] / [[name]] where they are tables, else inline values."""
    lines = []
    for k, v in d.items():
        if isinstance(v, dict):
            lines += [f"[{k}]"] + [f"{kk} = {_toml(vv)}" for kk, vv in v.items()]
        elif isinstance(v, list) and v and all(isinstance(t, dict) for t in v):
            for t in v:
                lines += [f"[[{k}]]"] + [f"{kk} = {_toml(vv)}" for kk, vv in t.items()]
        else:
            lines.insert(0, f"{k} = {_toml(v)}")  # before any table header: a top-level key
    return "\n".join(lines) + "\n"


def _kind(v) -> str:
    return next(k for k, x in KINDS.items() if type(x) is type(v))


def mutants():
    """(label, rig dict) for every value and every table of GOOD replaced by each other type."""
    import copy

    def wrong(key, v):
        ok = {_kind(v)} | ALSO.get(key, set()) | ALSO.get(_kind(v), set())
        return [(k, x) for k, x in KINDS.items() if k not in ok]

    for key, v in GOOD["camera"].items():
        for k, x in wrong(key, v):
            d = copy.deepcopy(GOOD)
            d["camera"][key] = x
            yield f"camera.{key}={k}", d
    for i, jt in enumerate(GOOD["joint"]):
        for key, v in jt.items():
            for k, x in wrong(key, v):
                d = copy.deepcopy(GOOD)
                d["joint"][i][key] = x
                yield f"joint{i}.{key}={k}", d
    for top in ("camera", "joint", "gripper"):
        for k, x in KINDS.items():
            if (top == "joint" and k == "array") or (top != "joint" and k == "table"):
                continue
            d = copy.deepcopy(GOOD)
            d[top] = x
            yield f"{top}={k}", d
    d = copy.deepcopy(GOOD)
    d["joint"] = [1, 2]
    yield "joint=[1, 2]", d
    d = copy.deepcopy(GOOD)
    d["joint"] = [GOOD["joint"][0], [1]]
    yield "joint#2=array", d
    for key, x in (("port", 3), ("baudrate", "fast"), ("baudrate", {"k": 1})):
        d = copy.deepcopy(GOOD)
        d["gripper"] = {"port": "/dev/ttyACM0", key: x}
        yield f"gripper.{key}={x!r}", d


MUTANTS = list(mutants())


def test_the_good_file_passes(tmp_path, capsys):
    p = tmp_path / "good.toml"
    p.write_text(dumps(GOOD))
    assert main(["rig", "check", "--rig", str(p)]) == 0, capsys.readouterr()


def test_every_wrong_type_is_one_line_and_exit_2(tmp_path, capsys):
    assert len(MUTANTS) > 100
    failures = []
    for n, (label, d) in enumerate(MUTANTS):
        p = tmp_path / f"bad{n}.toml"
        p.write_text(dumps(d))
        code = main(["rig", "check", "--rig", str(p)])
        err = capsys.readouterr().err.strip()
        key = label.split("=")[0].split(".")[-1].split("#")[0]
        key = {"joint0": "joint", "joint1": "joint"}.get(key, key)
        if not (code == 2 and len(err.splitlines()) == 1 and str(p) in err and key in err):
            failures.append(f"{label}: exit {code}, stderr {err!r}")
    assert not failures, "\n".join(failures[:10])


@pytest.mark.parametrize("label", ["camera=int", "joint=[1, 2]", "joint0.id=str", "joint0.min=table"])
def test_wrong_types_through_the_real_command_line(tmp_path, label):
    d = dict(MUTANTS)[label]
    p = tmp_path / "bad.toml"
    p.write_text(dumps(d))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "i2j", "rig", "check", "--rig", str(p)], capture_output=True,
                       text=True, env=env, timeout=60)
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert str(p) in r.stderr and "must be" in r.stderr
