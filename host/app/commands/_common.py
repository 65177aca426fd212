"""Helpers shared by the subcommands: argument parsing at the edges (degrees, lists)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from armloop.host.model.arm import ArmModel, load_model
from armloop.host.model.errors import ArmloopError
from armloop.host.model.resources import resolve_arm


def add_subcommand(sub: Any, name: str, help: str, description: str, example: str):
    """Add a subparser whose --help ends with a worked example."""
    return sub.add_parser(
        name,
        help=help,
        description=description,
        epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def add_model_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="ARM.toml", type=resolve_arm,
                        help="arm description (docs/arm-format.md); a shipped example may be "
                             "named instead of a path: seed_arm, six_joint_arm")


def model_from_args(args: argparse.Namespace) -> ArmModel:
    return load_model(args.model)


def parse_joint_values(text: str, n: int, deg: bool, what: str) -> np.ndarray:
    """Parse ``"Q1,Q2,..."`` into n joint values in rad (``deg``: the text is in degrees)."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if len(parts) != n:
        raise ArmloopError(f"{what}: expected {n} comma-separated joint values, got {len(parts)}")
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise ArmloopError(f"{what}: not a list of numbers: {text!r}") from None
    if not np.all(np.isfinite(values)):
        raise ArmloopError(f"{what}: values must be finite: {text!r}")
    return np.radians(values) if deg else values


def print_json(data: Any) -> None:
    json.dump(data, sys.stdout, indent=2, default=_jsonable)
    sys.stdout.write("\n")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def deg(x: float) -> float:
    return math.degrees(x)
