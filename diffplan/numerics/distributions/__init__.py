"""p_target and p_n: the kinds of target and noise (`kinds`) and their laws (`laws`).

`kinds` holds every target and noise kind with its whole contract (how it is read
from YAML, what check, forward, metrics and report ask of it) and imports no
torch, so that loading a problem stays light; `laws` is the torch side: seeded
sampling, log-density and score (docs/theory.md#notation). Nothing else in
diffplan branches on a kind.
"""

__all__: list[str] = []
