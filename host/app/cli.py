"""The ``armloop`` command line.

Each subcommand lives in its own module under :mod:`armloop.host.app.commands` and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a callable
``func(args) -> int``. Bad options (a number out of range, an output that cannot be
written) are refused while parsing, before any work starts; user errors
(:class:`armloop.host.model.errors.ArmloopError`) print one clear line and exit non-zero;
Ctrl-C exits 130 without a traceback; nothing else is caught.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import re
import sys
from collections.abc import Sequence

from armloop.host import __version__
from armloop.host.app import commands
from armloop.host.app.commands._common import check_paths
from armloop.host.model.errors import ArmloopError

DESCRIPTION = """\
armloop: plan robot-arm trajectories, generate fixed-point firmware for an
Arduino-class board, and prove the firmware computes what the model says.

Start with:  armloop seed-check          (the model against the seed article's figures)
             armloop plan examples/seed_arm.toml --from 0,0 --to 90,0 --deg --profile trapezoid
             armloop demo                (the whole pipeline, with plots and a report)
Every subcommand has --help with an example."""


class _Formatter(argparse.RawDescriptionHelpFormatter):
    pass


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="armloop", description=DESCRIPTION, formatter_class=_Formatter
    )
    parser.add_argument("--version", action="version", version=f"armloop {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"armloop.host.app.commands.{info.name}")
        if hasattr(module, "register"):
            module.register(sub)
    return parser


# Options whose values may start with a minus sign ("--to -30,45").
_VALUE_OPTIONS = {"--from", "--to", "--move", "--pose", "--target", "--waypoints"}
_NEGATIVE_LIST = re.compile(r"^-[0-9.]")


def _join_negative_values(argv: list[str]) -> list[str]:
    """Turn ``--to -30,45`` into ``--to=-30,45`` so argparse does not take it for a flag."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in _VALUE_OPTIONS and i + 1 < len(argv) and _NEGATIVE_LIST.match(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line ``argv`` (default ``sys.argv[1:]``); the exit status."""
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(_join_negative_values(list(sys.argv[1:] if argv is None
                                                                else argv)))
        except SystemExit as exc:  # --help, --version, or a usage error already printed
            return exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 2
        if not getattr(args, "func", None):
            parser.print_help()
            return 2
        check_paths(args)
        return int(args.func(args) or 0)
    except ArmloopError as exc:
        print(f"armloop: {exc.label}: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("armloop: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
