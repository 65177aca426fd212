"""Helpers shared by the subcommands: argument parsing at the edges (degrees, lists), and
the board-facing commands' port options and restart warning."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from armloop.host.link.resets import BoardMemory, Restart
from armloop.host.link.session import BoardLink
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


def add_no_reset_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-reset", action="store_true",
                        help="do not reset the board through DTR: keep DTR low from the open "
                             "(Windows), or leave it raised when the port closes so the next "
                             "open does not reset (Linux, macOS: the first open still "
                             "does); docs/serial-port.md")


def check_restart(port: str, link: BoardLink) -> Restart | None:
    """Whether the board on ``port`` restarted since this host last talked to it (its boot
    id differs from the one remembered) or as the port opened (its boot banner came)."""
    assert link.banner is not None
    return BoardMemory().check(port, link.banner, bool(link.boot_banners))


def remember_board(port: str, link: BoardLink) -> None:
    """Keep the board's boot id and last tick for the next session on ``port``."""
    if link.banner is not None:
        BoardMemory().remember(port, link.banner.boot_id, link.tick, link.banner.reset_cause)


def warn(text: str) -> None:
    print(f"armloop: warning: {text}", file=sys.stderr, flush=True)
