"""Helpers shared by the subcommands: argument parsing at the edges (degrees, lists),
numbers within limits, the files a command reads and writes, and the board-facing
commands' port options and restart warning.

Every option that names an output file or folder is checked when the command line is
parsed, before any work starts (:func:`add_output`); every numeric option has a range
and says why (:class:`Ranged`); no output may be one of the command's inputs
(:func:`check_paths`, run by the CLI after parsing).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from armloop.hil.ports import powered_up_here
from armloop.host.link.homing import pose_deg
from armloop.host.link.resets import BoardMemory, Restart
from armloop.host.link.session import BoardLink
from armloop.host.model.arm import ArmModel, load_model
from armloop.host.model.errors import ArmloopError
from armloop.host.model.resources import resolve_arm
from armloop.host.model.tuning import with_payload


def add_subcommand(sub: Any, name: str, help: str, description: str, example: str):
    """Add a subparser whose --help ends with a worked example."""
    return sub.add_parser(
        name,
        help=help,
        description=description,
        epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


# ----------------------------------------------------------------------------- numbers


def _show(x: float) -> str:
    if float(x).is_integer() and abs(x) < 1e15:
        return f"{int(x):,}"
    return f"{x:g}"


class Ranged:
    """An argparse ``type``: a number within [lo, hi] (``None``: no bound; ``lo_open`` /
    ``hi_open``: the bound itself excluded), refused with the range and ``why``.

    ``Ranged(1, 20_000, "Hz", "the board's timer")("0")`` raises
    ``ArgumentTypeError("0: must be between 1 and 20,000 Hz (the board's timer)")``.
    """

    def __init__(self, lo: float | None, hi: float | None, unit: str = "", why: str = "", *,
                 integer: bool = False, lo_open: bool = False, hi_open: bool = False) -> None:
        self.lo, self.hi, self.unit, self.why = lo, hi, unit, why
        self.integer, self.lo_open, self.hi_open = integer, lo_open, hi_open
        self.__name__ = "whole number" if integer else "number"  # argparse's messages

    def _unit(self) -> str:
        return self.unit if self.unit in ("", "°", "%") else f" {self.unit}"

    def describe(self) -> str:
        """The range in words: "between 1 and 20,000 Hz", "above 0 s", ..."""
        u = self._unit()
        lo = None if self.lo is None else _show(self.lo)
        hi = None if self.hi is None else _show(self.hi)
        if lo is not None and hi is not None:
            if not (self.lo_open or self.hi_open):
                return f"between {lo} and {hi}{u}"
            return (f"{'above' if self.lo_open else 'at least'} {lo}{u} and "
                    f"{'below' if self.hi_open else 'at most'} {hi}{u}")
        if lo is not None:
            return f"{'above' if self.lo_open else 'at least'} {lo}{u}"
        if hi is not None:
            return f"{'below' if self.hi_open else 'at most'} {hi}{u}"
        return "a finite number"

    def problem(self, value: float) -> str | None:
        """Why ``value`` is refused, or None."""
        ok = math.isfinite(value)
        if ok and self.lo is not None:
            ok = value > self.lo if self.lo_open else value >= self.lo
        if ok and self.hi is not None:
            ok = value < self.hi if self.hi_open else value <= self.hi
        if ok:
            return None
        return f"must be {self.describe()}" + (f" ({self.why})" if self.why else "")

    def check(self, value: float, option: str) -> float:
        """``value`` if within the range, else an :class:`ArmloopError` naming ``option``."""
        problem = self.problem(value)
        if problem:
            raise ArmloopError(f"{option} {_show(value)}: {problem}")
        return value

    def __call__(self, text: str) -> float:
        try:
            value: float = int(text) if self.integer else float(text)
        except ValueError:
            kind = "a whole number" if self.integer else "a number"
            raise argparse.ArgumentTypeError(f"{text!r} is not {kind}") from None
        problem = self.problem(value)
        if problem:
            raise argparse.ArgumentTypeError(f"{text}: {problem}")
        return value


#: Control and sample rates: what the board's control tick can run.
RATE_HZ = Ranged(1, 20_000, "Hz", "the board's control tick: Timer1 at 16 MHz, where one "
                 "joint's control step alone takes about 1,000 cycles")
#: Serial baud rates: what the ATmega's UART can do at 16 MHz.
BAUD = Ranged(300, 2_000_000, "baud", "the ATmega's UART at 16 MHz: 2 Mbaud at most, 300 "
              "the slowest standard rate", integer=True)
#: Payload the model does not know about (kg).
PAYLOAD_ERROR_KG = Ranged(-100, 100, "kg", "more than 100 kg is beyond any arm a hobby "
                          "board drives; the payload itself must stay >= 0")


def payload_plant(model: ArmModel, extra_kg: float) -> ArmModel | None:
    """The arm with ``--payload-error`` kg more payload than ``model`` knows (None: none)."""
    if not extra_kg:
        return None
    if model.tip.payload_mass + extra_kg < 0:
        raise ArmloopError(f"--payload-error {extra_kg:g}: leaves a negative payload (the "
                           f"model's is {model.tip.payload_mass:g} kg)")
    return with_payload(model, extra_kg)


# ----------------------------------------------------------------------------- paths


class _PathArg(str):
    """A path given on the command line, with the option that gave it."""

    option: str
    output: bool

    def __new__(cls, text: str, option: str, output: bool) -> _PathArg:
        obj = super().__new__(cls, text)
        obj.option, obj.output = option, output
        return obj


def _probe(folder: Path, what: str) -> str | None:
    """Create and remove a file in ``folder``: the honest test that it is writable (for
    root, permissions say yes to nearly everything; /proc and read-only mounts say no)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".armloop-probe-", dir=folder)
    except OSError as exc:
        return f"cannot create {what} in {folder}: {exc.strerror}"
    os.close(fd)
    os.unlink(name)
    return None


def output_file_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be written as a file (written atomically: a new file in its
    folder replaces it), or None. Nothing is left behind."""
    p = Path(path)
    if p.is_dir():
        return "is a folder, not a file"
    if p.exists() and not p.is_file():
        return "is not a regular file (an output file is replaced by a new file)"
    folder = p.parent
    if not folder.exists():
        return f"folder {folder} does not exist"
    if not folder.is_dir():
        return f"{folder} is not a folder"
    problem = _probe(folder, "files")
    if problem:
        return problem
    if p.exists() and not os.access(p, os.W_OK):
        return "is read-only"
    return None


def output_dir_problem(path: str | Path) -> str | None:
    """Why ``path`` cannot be an output folder (created if missing), or None."""
    p = Path(path)
    if p.exists():
        if not p.is_dir():
            return "is a file, not a folder"
        return _probe(p, "files")
    ancestor = p.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        return f"{ancestor} is not a folder"
    return _probe(ancestor, "folders")


def _path_type(option: str, check: Callable[[str], str | None] | None,
               output: bool) -> Callable[[str], _PathArg]:
    def convert(text: str) -> _PathArg:
        if not text:
            raise argparse.ArgumentTypeError("an empty path")
        problem = check(text) if check else None
        if problem:
            raise argparse.ArgumentTypeError(f"{text}: {problem}")
        return _PathArg(text, option, output)

    convert.__name__ = "path"
    return convert


def _input_problem(text: str) -> str | None:
    p = Path(text)
    if p.is_dir():
        return "is a folder, not a file"
    if not p.exists():
        return "no such file"
    if not os.access(p, os.R_OK):
        return "cannot be read"
    return None


def add_output(parser: argparse.ArgumentParser | Any, *flags: str, folder: bool = False,
               **kw: Any) -> argparse.Action:
    """Add an option that names an output file (or ``folder``). Its value is checked when
    the command line is parsed: the folder exists and a file can be created in it, the
    path is not a folder (a file, for ``folder``), so a command never fails for its output
    only after the work is done."""
    check = output_dir_problem if folder else output_file_problem
    return parser.add_argument(*flags, type=_path_type(flags[-1], check, True), **kw)


def add_input(parser: argparse.ArgumentParser | Any, *flags: str, **kw: Any) -> argparse.Action:
    """Add an option that names an input file: it must exist and be a readable file."""
    return parser.add_argument(*flags, type=_path_type(flags[-1], _input_problem, False), **kw)


def model_path(option: str = "ARM.toml") -> Callable[[str], _PathArg]:
    """The argparse ``type`` of an ``ARM.toml`` argument: a path, or a shipped example's
    name (loading the model reports a missing or malformed file)."""
    def convert(text: str) -> _PathArg:
        return _PathArg(resolve_arm(text), option, False)

    convert.__name__ = "path"
    return convert


def _same_file(a: str, b: str) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def _paths(args: argparse.Namespace) -> Iterator[_PathArg]:
    for value in vars(args).values():
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, _PathArg):
                yield v


def check_paths(args: argparse.Namespace) -> None:
    """Refuse an output that is one of the inputs (also through another path, a symlink or
    a hard link) unless ``--force`` is given, and two outputs that are the same file."""
    given = list(_paths(args))
    outputs = [p for p in given if p.output]
    inputs = [p for p in given if not p.output]
    for out in outputs:
        for inp in inputs:
            if _same_file(out, inp) and not getattr(args, "force", False):
                hint = ("; give --force to overwrite it" if hasattr(args, "force")
                        else ": write elsewhere")
                raise ArmloopError(f"{out.option} {out}: is the input {inp.option} ({inp})"
                                   f"{hint}")
    for i, a in enumerate(outputs):
        for b in outputs[i + 1:]:
            if _same_file(a, b):
                raise ArmloopError(f"{a.option} and {b.option} both name {a}: give each "
                                   "its own file")


# ----------------------------------------------------------------------------- arguments


def add_model_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="ARM.toml", type=model_path(),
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


def add_link_arguments(p: argparse.ArgumentParser) -> None:
    """``--port``, ``--baud`` and ``--no-reset``: the options of every command that talks to
    a board."""
    p.add_argument("--port", metavar="PORT",
                   help="serial port, or 'emulated' for the simavr rig's board the arm is "
                   "wired for (default: find one)")
    p.add_argument("--baud", type=BAUD, default=250000,
                   help="baud rate (default 250000, the firmware's)")
    add_no_reset_argument(p)


def add_bare_argument(p: argparse.ArgumentParser) -> None:
    """``--bare``: the emulated board without the arm at its pins."""
    p.add_argument("--bare", action="store_true",
                   help="--port emulated: the chip alone, no arm at its pins (by default the "
                   "arm is co-simulated there from the model, in real time)")


def check_restart(port: str, link: BoardLink) -> Restart | None:
    """Whether the board on ``port`` restarted since this host last talked to it (its boot
    id differs from the one remembered) or as the port opened (its boot banner came).
    None for an emulated board this command powered up: its boot is the power-up (a
    restart later in the session still ends it, :class:`BoardLink`'s reset detection)."""
    assert link.banner is not None
    if powered_up_here(port):
        return None
    return BoardMemory().check(port, link.banner, bool(link.boot_banners))


def remember_board(port: str, link: BoardLink, model: ArmModel | None = None,
                   pose_lost: bool | None = None) -> None:
    """Keep the board's boot id and last tick (with ``model``: the arm's measured pose) for
    the next session on ``port``; nothing for an emulated board this command powered up
    (the next command powers up another)."""
    if link.banner is not None and not powered_up_here(port):
        pose = None if model is None else pose_deg(link, model)
        BoardMemory().remember(port, link.banner.boot_id, link.tick, link.banner.reset_cause,
                               pose, pose_lost)


def warn(text: str) -> None:
    print(f"armloop: warning: {text}", file=sys.stderr, flush=True)
