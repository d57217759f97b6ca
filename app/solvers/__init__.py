"""Solvers, chosen by name (``--method``). Each is a module with ``solve(Observations) -> SolveResult``.

The registry maps a name to its module, imported only when chosen; adding a solver is one module and
one line here.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from app.errors import InputError
from app.solvers.observations import Observations
from app.solvers.result import SolveResult

SOLVERS: dict[str, str] = {
    "bundle": "app.solvers.bundle",
    "paper": "app.solvers.paper",
}
DEFAULT_METHOD = "bundle"


def get_solver(name: str) -> Callable[[Observations], SolveResult]:
    if name not in SOLVERS:
        raise InputError(f"--method: unknown method {name!r} (choose from {', '.join(SOLVERS)})")
    return importlib.import_module(SOLVERS[name]).solve


__all__ = ["DEFAULT_METHOD", "SOLVERS", "Observations", "SolveResult", "get_solver"]
