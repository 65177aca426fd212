"""The seed article's figures, recomputed by the model.

Each module in this package registers figures with :func:`figure`. A figure
function returns the model's value; the registry holds the value the seed prints
and how closely the two must agree (by default: equal when rounded to the digits
the seed prints). ``armloop seed-check`` and the test suite run them all.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class SeedFigure:
    id: str  # stable id, e.g. "trapezoid.total_time"
    description: str
    seed: float  # the value printed in the seed article
    tolerance: float  # |value - seed| allowed
    compute: Callable[[], float]


@dataclass(frozen=True)
class FigureResult:
    figure: str
    description: str
    value: float
    seed: float
    tolerance: float
    ok: bool


_REGISTRY: dict[str, SeedFigure] = {}


def figure(id: str, seed: float, description: str, digits: int | None = None,
           tolerance: float | None = None) -> Callable[[Callable[[], float]], Callable[[], float]]:
    """Register a figure. ``digits``: the seed prints this many decimals, so the value
    must round to it (tolerance half a unit in the last digit); or give ``tolerance``."""
    if (digits is None) == (tolerance is None):
        raise ValueError("give exactly one of digits or tolerance")
    tol = 0.5 * 10.0 ** (-digits) + 1e-12 if digits is not None else float(tolerance)

    def register(fn: Callable[[], float]) -> Callable[[], float]:
        if id in _REGISTRY:
            raise ValueError(f"seed figure {id!r} registered twice")
        _REGISTRY[id] = SeedFigure(id, description, seed, tol, fn)
        return fn

    return register


def all_figures() -> list[SeedFigure]:
    for info in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{info.name}")
    return list(_REGISTRY.values())


def run_all() -> list[FigureResult]:
    results = []
    for f in all_figures():
        value = float(f.compute())
        ok = abs(value - f.seed) <= f.tolerance
        results.append(FigureResult(f.id, f.description, value, f.seed, f.tolerance, ok))
    return results
