"""The network's inference engines: ONNX Runtime where it is installed, torch as the fallback.

An engine runs the network alone: ``engine(x)`` takes the preprocessed batch ``x`` float32
``[N, 3, H, W]`` (:meth:`i2j.sensor.preprocess.Preprocess.array`) and returns ``(value [N, J] rad,
log_sigma [N, J])`` as float32 numpy arrays; everything after it is :mod:`i2j.sensor.readout`.

- ``onnx``: :class:`OnnxEngine`, the checkpoint's exported form (:mod:`i2j.sensor.exported`) on
  ONNX Runtime's CPU provider. Needs neither torch nor its import (≈ 2 s on a 2-core machine).
- ``torch``: :class:`TorchEngine`, the checkpoint's model in eager mode (inference mode,
  channels-last memory): no tracing or compiling at load.

``engine="auto"`` (the default of :meth:`i2j.sensor.JointSensor.load`) picks ``onnx`` where
``onnxruntime`` imports (``pip install -e ".[fast]"``) and ``torch`` otherwise.
``threads``: intra-op threads of the network. ONNX Runtime's default here is 1, what the live
loop runs on a small CPU: the camera's thread (and the recorder's) run beside the sensor, and a
2-thread region stalls whenever one of them holds the other core
(:func:`controller.servo_loop.loop_threads`); 2 threads are faster only on a free core
(docs/journal/sensor.md, 2026-12-18). torch's default is torch's own setting (process-wide), as
before. Batch work (replay, evaluation) uses the cores through whole batches on worker threads
instead, where :func:`free_core` says a core is free.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from i2j.errors import SensorError

ENGINES = ("auto", "onnx", "torch")


def onnx_available() -> bool:
    """Whether ONNX Runtime imports here (installed with the ``fast`` extra)."""
    try:
        import onnxruntime  # noqa: F401
    except Exception:  # absent, or an install that cannot load: the torch engine serves
        return False
    return True


def exporter_available() -> bool:
    """Whether a checkpoint can be exported here (``torch.onnx.export`` needs the onnx package)."""
    try:
        import onnx  # noqa: F401
    except Exception:
        return False
    return True


def usable_cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _own_running() -> int:
    """This process's threads in state R (runnable), from ``/proc/self/task/*/stat``."""
    n = 0
    for task in os.scandir("/proc/self/task"):
        try:
            with open(os.path.join(task.path, "stat")) as f:
                n += f.read().rsplit(")", 1)[1].split()[0] == "R"
        except (OSError, IndexError):
            pass
    return n


def others_running(samples: int = 5, every: float = 0.004) -> float | None:
    """How many threads of other processes are runnable now: the median over ``samples`` looks,
    ``every`` s apart, of ``/proc/loadavg``'s instantaneous count of runnable threads less this
    process's own (a library's spinning worker threads are not another's load); None where
    ``/proc`` is not readable."""
    counts = []
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                counts.append(int(f.read().split()[3].split("/")[0]) - _own_running())
        except (OSError, ValueError, IndexError):
            return None
        if i + 1 < samples:
            time.sleep(every)
    return float(np.median(counts))


def free_core() -> bool:
    """Whether the machine has a core to spare for a worker thread beside this one (a replay's or
    an evaluation's read-ahead): the other runnable threads now (:func:`others_running`, a median
    of a few looks over 16 ms) leave at least one usable core beside the calling thread's. Where
    ``/proc/loadavg``'s instantaneous count is not readable, the 1-minute load average below the
    usable cores less one (that average counts this process's own recent work, so it errs towards
    no worker). On cores busy with other work such a worker measured slower than none
    (docs/journal/replay.md)."""
    others = others_running()
    if others is not None:
        return usable_cores() - 1 - max(others, 0.0) >= 1
    try:
        return os.getloadavg()[0] < usable_cores() - 1
    except OSError:
        return False


def check_engine(engine: str) -> str:
    """``engine`` if it is one of :data:`ENGINES`, else :class:`SensorError` saying what to pass."""
    if engine not in ENGINES:
        raise SensorError(f"engine {engine!r}: use one of {', '.join(ENGINES)}")
    return engine


def resolve_engine(engine: str) -> str:
    """``auto`` → ``onnx`` where ONNX Runtime imports, else ``torch``; ``onnx`` where it does not
    import → :class:`SensorError` with the install hint."""
    engine = check_engine(engine)
    if engine == "torch":
        return "torch"
    if onnx_available():
        return "onnx"
    if engine == "onnx":
        raise SensorError("engine 'onnx' needs onnxruntime, which does not import here: "
                          "pip install -e \".[fast]\" (or onnxruntime), or pass engine='torch'")
    return "torch"


class OnnxEngine:
    """An exported network (``.onnx``, input ``x``, outputs ``value`` and ``log_sigma``) on ONNX
    Runtime's CPU provider, ``threads`` intra-op threads, no spinning (a spinning pool takes a
    core from whatever else runs on a small machine)."""

    name = "onnx"

    def __init__(self, path: str | os.PathLike, threads: int = 1) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        self.threads = max(1, int(threads))
        so = ort.SessionOptions()
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.log_severity_level = 3  # errors only: ORT's notes on unused initialisers are not the user's business
        self.session = ort.InferenceSession(str(self.path), so, providers=["CPUExecutionProvider"])
        self._out = ["value", "log_sigma"]

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, ls = self.session.run(self._out, {"x": x})
        return v, ls

    def with_threads(self, threads: int) -> "OnnxEngine":
        """This engine on ``threads`` threads (a new session where the count differs)."""
        return self if max(1, int(threads)) == self.threads else OnnxEngine(self.path, threads)


class TorchEngine:
    """A :class:`i2j.sensor.models.JointNet` in eager mode. ``threads`` sets torch's intra-op
    threads (process-wide: torch has one setting); None leaves torch's setting as it is."""

    name = "torch"

    def __init__(self, model, threads: int | None = None) -> None:
        import torch

        self._torch = torch
        self.model = model.eval().to(memory_format=torch.channels_last)
        if threads is not None:
            torch.set_num_threads(max(1, int(threads)))

    @property
    def threads(self) -> int:
        """torch's intra-op threads now (one setting for the process)."""
        return self._torch.get_num_threads()

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        torch = self._torch
        with torch.inference_mode():
            v, ls = self.model(torch.from_numpy(x).contiguous(memory_format=torch.channels_last))
        return v.numpy(), ls.numpy()

    def with_threads(self, threads: int) -> "TorchEngine":
        self._torch.set_num_threads(max(1, int(threads)))
        return self
