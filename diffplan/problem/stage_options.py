"""The stage sections (`forward:`, `train:`, `rollout:`, `report:`, `check:`) -> the dataclasses of `options.py`.

    stages, train_init, applied = read_stages(reader, top, closed_form, depth)

Each option is validated from its field's type annotation and metadata, so a
new option needs no code here. `train:` may hold one block per algorithm
(`train: {epochs: 2000, kl: {epochs: 300}}`): options that apply only when that
algorithm runs.
"""
from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from ..errors import Location
from ..stages.train.registry import ALGORITHMS, resolve_algorithm
from . import expr as _expr
from .model import default_plot
from .nodes import close, join, names_list
from .options import STAGE_OPTIONS, WARM_START_OPTIONS
from .yamlpos import Node

if TYPE_CHECKING:
    from .sections import ProblemReader

__all__ = ["read_stages"]

# options whose tuple of state names has a fixed length (min(n, number of states))
_NAME_TUPLE_LENGTH = {("report", "plot"): 2}


#: what `train.algorithm: auto` sets of Algorithm 1 where it picks it (a driftless system that needs
#: brackets of depth KL_DEPTH or more), unless the kl block or `--set train.<option>` gives them: the
#: warm start from the score network, then a short fine-tune on the energy distance (on the untuned
#: car and trailer: docs/results.md#the-kinematic-car-looked-into). The top-level options are the score fit's.
AUTO_KL = {"init": "score", "epochs": 120, "loss": "energy"}  # init first: the others apply only where it is score


def read_stages(r: ProblemReader, top: Mapping[str, Node], closed_form: bool,
                depth=None) -> tuple[dict[str, Any], Any, tuple]:
    """Every stage section of the document, defaults filled in.

    Args:
        r: the problem's reader (its states are declared).
        top: the document's top-level nodes by key.
        closed_form: the LTI closed form applies (for `train.algorithm: auto`).
        depth: a callable giving the bracket depth of a driftless system (None where it has a
            drift), for `train.algorithm: auto`; None: auto never picks kl.

    Returns:
        The options by section, the `TrainOptions` of the warm start's score fit
        (train.init = score) or None, and (option, value) of each `AUTO_KL` setting applied.
    """
    train_init = None
    stages: dict[str, Any] = {}
    applied: tuple = ()
    for sec, cls in STAGE_OPTIONS.items():
        stages[sec], init, got = _stage(r, top.get(sec), sec, cls, closed_form, depth)
        train_init = init if init is not None else train_init
        applied += got
    return stages, train_init, applied


def _stage(r: ProblemReader, node: Node | None, section: str, cls: type, closed_form: bool, depth=None):
    fields_ = {f.name: f for f in dataclasses.fields(cls)}
    # `train.<algorithm>` blocks: train options that apply only when that algorithm runs
    # (`train: {epochs: 2000, kl: {epochs: 300}}`); `--set train.<option>` wins
    blocks_allowed = tuple(ALGORITHMS) if section == "train" else ()
    entries = (r.mapping(node, section, [*fields_, *blocks_allowed], what="option")
               if node is not None else {})
    blocks = {k: entries.pop(k) for k in blocks_allowed if k in entries}
    values = {name: _option(r, n, join(section, name), fields_[name])
              for name, n in entries.items()}
    parsed_blocks: dict[str, dict[str, tuple[Any, bool]]] = {}
    inner = [f for f in fields_ if f != "algorithm"]
    for name, bnode in blocks.items():  # every block is validated, whichever algorithm runs
        where = join(section, name)
        sub = r.mapping(bnode, where, inner, what="option")
        parsed_blocks[name] = {k: (_option(r, n, join(where, k), fields_[k]),
                                   not isinstance(n.where, Location))  # from --set
                               for k, n in sub.items()}

    def merged(algo: str) -> dict[str, Any]:
        """The top-level options with train.<algo>'s on top; `--set train.<k>` wins over the
        file's block, `--set train.<algo>.<k>` over both."""
        out = dict(values)
        for k, (v, from_cli) in parsed_blocks.get(algo, {}).items():
            top_node = entries.get(k)
            if not from_cli and top_node is not None and not isinstance(top_node.where, Location):
                continue  # `--set train.<k>` given on the command line wins over the block
            out[k] = v
        return out

    if section == "train":
        auto = values.get("algorithm", "auto") == "auto"
        algo = ALGORITHMS[resolve_algorithm(values.get("algorithm", "auto"), closed_form, depth)]
        final = merged(algo.name)
        applied = []
        if auto and algo.name == "kl":  # auto picked Algorithm 1: its warm start and fine-tune
            block = parsed_blocks.get("kl", {})
            for k, v in AUTO_KL.items():
                top_node = entries.get(k)
                from_cli = top_node is not None and not isinstance(top_node.where, Location)
                # the file's top-level epochs are the score fit's; its loss and init are the user's. The
                # fine-tune's settings only where it fine-tunes (an `init: none` of the user's keeps kl's own)
                if k != "init" and final.get("init") != "score":
                    continue
                if k not in block and not from_cli and (k == "epochs" or top_node is None):
                    final[k] = v
                    applied.append((k, v))
        train_init = None
        if algo.warm_start and final.get("init", "none") == "score":
            # Algorithm 1 warm-started from Algorithm 2: the score network is fitted with the
            # train options as the `score` algorithm would see them, except for Algorithm 2's
            # own options given in the kl block (they have no other use there)
            warm = merged("score")
            warm.update({k: final[k] for k in WARM_START_OPTIONS if k in parsed_blocks.get(algo.name, {})})
            train_init = cls(**{**warm, "algorithm": "score", "init": "none"})
        return cls(**final), train_init, tuple(applied)
    if section == "report" and "plot" not in values:
        values["plot"] = default_plot(r.states)
    return cls(**values), None, ()


def _option(r: ProblemReader, node: Node, path: str, f: dataclasses.Field) -> Any:
    md = f.metadata
    bounds = {k: md[k] for k in ("gt", "min", "max") if k in md}
    kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if kind == "int":
        return r.integer(node, path, **bounds)
    if kind == "float":
        return r.number(node, path, **bounds)
    if kind == "bool":
        return r.boolean(node, path)
    if kind == "str":
        return r.string(node, path, md.get("choices"))
    if kind == "Any":  # a number within bounds, or one of the choices (e.g. bandwidth)
        choices = md.get("choices", ())
        if node.kind == "scalar" and node.tag == "str" and (
                node.value in choices or not _is_constant(node.value)):
            if node.value not in choices:
                what = "an integer" if md.get("integer") else "a number"
                raise node.error(path, f"expected {what} or one of {names_list(choices)}, "
                                       f"got {node.show()}{close(node.value, choices)}")
            return node.value
        if md.get("integer"):
            return r.integer(node, path, **bounds)
        return r.number(node, path, **bounds)
    tup = re.fullmatch(r"tuple\[(\w+), \.\.\.\]", kind)
    if tup is None:
        raise TypeError(f"options field {path} has an unsupported type {kind!r}")
    elem = tup.group(1)
    if md.get("names"):
        length = _NAME_TUPLE_LENGTH.get(tuple(path.split(".")))
        length = None if length is None else min(length, len(r.states))
        items = r.seq(node, path, length, "distinct state names")
        idx = [r.state(n, f"{path}[{i}]") for i, n in enumerate(items)]
        for i, n in enumerate(items):
            if idx.index(idx[i]) != i:
                raise n.error(f"{path}[{i}]", f"`{r.states[idx[i]]}` is listed twice")
        return tuple(r.states[i] for i in idx)
    items = r.seq(node, path, what={"int": "integers", "float": "numbers"}.get(elem, elem + "s"))
    if elem == "int":
        return tuple(r.integer(n, f"{path}[{i}]", **bounds) for i, n in enumerate(items))
    if elem == "float":
        return tuple(r.number(n, f"{path}[{i}]", **bounds) for i, n in enumerate(items))
    if elem == "str":
        return tuple(r.string(n, f"{path}[{i}]", md.get("choices")) for i, n in enumerate(items))
    raise TypeError(f"options field {path} has an unsupported element type {elem!r}")


def _is_constant(text: str) -> bool:
    try:
        _expr.parse_constant(text)
        return True
    except _expr.ExprError:
        return False
