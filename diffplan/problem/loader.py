"""Problem files -> validated `Problem` (YAML read safely, with positions; `--set` overrides).

    problem = load_problem("problems/unicycle.yaml", ["train.epochs=200"])

Every error is a `ProblemError` that names the place (`file:line:col`, or the
`--set` override it came from), the key path (`obstacles[0].ball.radius`)
and what was expected. The work is split by concern: `overrides` (`--set`),
`nodes` (typed, located node reading), `sections` (the problem sections),
`stage_options` (the stage sections, validated from the dataclasses of
`options.py`), `canon` (the canonical content of each section, from which
stages build cache keys) and `writer` (`diffplan init`).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ..errors import Location, ProblemError
from .model import Problem
from .overrides import Override, apply_override, parse_override
from .sections import ProblemReader
from .yamlpos import Node, compose

__all__ = ["load_problem", "load_problem_text"]


def load_problem(path: str | Path, overrides: Sequence[str] = ()) -> Problem:
    """Read and validate a problem file (docs/problem-format.md).

    Args:
        path: the YAML problem file. It is parsed, never evaluated as code.
        overrides: `--set` style `key.path=value` strings applied on top of the file.

    Returns:
        The immutable `Problem`, defaults filled in.

    Raises:
        ProblemError: with file, line, column and key path, for any invalid input.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ProblemError("no such problem file", file=str(path)) from None
    except OSError as exc:
        raise ProblemError(f"cannot read the problem file: {exc.strerror}", file=str(path)) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProblemError(f"not UTF-8 text (byte {exc.start})", file=str(path)) from None
    return _load(text, str(path), overrides, p.resolve().parent, p.resolve(), p.stem)


def load_problem_text(text: str, *, file: str = "<string>", overrides: Sequence[str] = (),
                      base_dir: str | Path | None = None) -> Problem:
    """Like `load_problem`, for a problem given as text.

    Args:
        text: the YAML document.
        file: the name errors give for it.
        overrides: `key.path=value` strings applied on top.
        base_dir: the folder relative `samples:` paths are read from (default: the working folder).

    Returns:
        The immutable `Problem`.
    """
    stem = Path(file).stem if file != "<string>" else "problem"
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    return _load(text, file, overrides, base, None, stem)


def _load(text: str, file: str, overrides: Sequence[str], base_dir: Path, source: Path | None,
          stem: str) -> Problem:
    parsed = [ov if isinstance(ov, Override) else parse_override(ov) for ov in overrides]
    root = compose(text, file)
    if root is None:  # an empty file: report missing keys at its start
        root = Node("map", Location(file, 1, 1))
    for ov in parsed:
        apply_override(root, ov)
    return ProblemReader(file, base_dir, source, stem).problem(root)
