"""The export formats: how a law module is written to a file and how that file is run back.

    FORMATS["onnx"].write(program, path)            # program: a torch.export.ExportedProgram
    run = FORMATS["onnx"].runner(path)              # run(t (B,) float32, x (B, d) float32) -> u (B, m)

Both formats start from one `torch.export` program with a dynamic batch dimension. `onnx` is
torch's current (torch.export-based, "dynamo") ONNX exporter, which needs onnx and onnxscript,
and is run back with onnxruntime; `torch` is the program itself as a `.pt2` file
(`torch.export.save`), which `torch.export.load` reads with torch alone. TorchScript, the other
candidate, is deprecated upstream; a `.pt2` holds only aten operators and constants, so it loads
without diffplan (docs/export.md#formats).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from importlib import import_module
from pathlib import Path
from typing import Callable

import numpy as np

from ...errors import StageError

__all__ = ["INPUTS", "OUTPUT", "Format", "FORMATS", "trace"]

INPUTS = ("t", "x")  # the exported model's input names, in order
OUTPUT = "u"


def trace(law, d: int):
    """The law module as a `torch.export` program whose batch size is dynamic.

    Args:
        law: the module of `law.exportable_law`.
        d: the state dimension.

    Returns:
        The `torch.export.ExportedProgram` of forward(t (B,), x (B, d)).
    """
    import torch

    batch = torch.export.Dim("batch", min=1)
    example = (torch.linspace(0.0, 1.0, 3, dtype=torch.float32), torch.zeros(3, d, dtype=torch.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torch's notices about its own internals
        return torch.export.export(law, example, dynamic_shapes=({0: batch}, {0: batch}))


def _write_onnx(program, path: Path) -> None:
    import logging

    import torch

    # onnx_ir logs a warning per empty attribute the exporter writes (a data-dependent gather's
    # row count, for one) and torch's exporter one per torchvision operator it cannot register:
    # notices about the exporters' internals, not about the law
    quiet = [logging.getLogger(name) for name in ("onnx_ir", "torch.onnx")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            onx = torch.onnx.export(program, input_names=list(INPUTS), output_names=[OUTPUT], dynamo=True,
                                    verbose=False, optimize=True)
        onx.save(str(path))
    finally:
        for q, level in zip(quiet, levels):
            q.setLevel(level)


def _run_onnx(path: Path) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.log_severity_level = 3  # errors only
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return lambda t, x: session.run([OUTPUT], {"t": np.asarray(t, np.float32), "x": np.asarray(x, np.float32)})[0]


def _write_pt2(program, path: Path) -> None:
    import torch

    torch.export.save(program, str(path))


def _run_pt2(path: Path) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    import torch

    module = torch.export.load(str(path)).module()

    def run(t, x):
        with torch.no_grad():
            return module(torch.as_tensor(np.asarray(t, np.float32)), torch.as_tensor(np.asarray(x, np.float32))).numpy()

    return run


@dataclass(frozen=True)
class Format:
    name: str
    suffix: str  # the default file's extension
    needs: tuple[str, ...]  # modules beyond torch (the `export` extra)
    writer: Callable[[object, Path], None]
    loader: Callable[[Path], Callable[[np.ndarray, np.ndarray], np.ndarray]]

    def require(self) -> None:
        """Refuse (exit 2), before anything runs, when a module the format needs is missing."""
        missing = []
        for mod in self.needs:
            try:
                import_module(mod)
            except ImportError:
                missing.append(mod)
        if missing:
            raise StageError(f"export --format {self.name} needs {', '.join(missing)}: install the extra with "
                             f"pip install 'diffplan[export]' (or pip install {' '.join(self.needs)})")

    def write(self, program, path: Path) -> None:
        self.writer(program, Path(path))

    def runner(self, path: Path) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """run(t (B,), x (B, d)) -> u (B, m) numpy float32, evaluated by the format's own runtime."""
        return self.loader(Path(path))


#: --format -> how the law is written and run back
FORMATS: dict[str, Format] = {f.name: f for f in (
    Format("onnx", ".onnx", ("onnx", "onnxscript", "onnxruntime"), _write_onnx, _run_onnx),
    Format("torch", ".pt2", (), _write_pt2, _run_pt2),
)}
