"""``armloop bench``: measured costs and budgets (host timings, AVR cycles, bytes)."""

from __future__ import annotations

import argparse
import sys

from armloop.host.app.bench import sections
from armloop.host.app.commands._common import add_subcommand, print_json
from armloop.host.model.errors import ArmloopError


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "bench",
        help="measure planning, sampling and firmware costs",
        description="Run the benchmarks and print the measured figures. Host timings are "
        "medians over repeats on this machine (compare them as ratios within one run); "
        "AVR figures are cycle counts on the emulated ATmega328P at 16 MHz.",
        example="armloop bench --json > bench.json",
    )
    p.add_argument("--only", metavar="SECTION", action="append",
                   help="run only this section (repeatable)")
    p.add_argument("--quick", action="store_true", help="fewer repeats and samples")
    p.add_argument("--json", action="store_true", help="figures as JSON, keyed by section")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    available = sections()
    chosen = args.only or list(available)
    for name in chosen:
        if name not in available:
            raise ArmloopError(f"--only: unknown section {name!r}; choose from "
                               f"{', '.join(available)}")
    results = {}
    for name in chosen:
        title, fn = available[name]
        if not args.json:
            print(f"[{name}] {title} ...", file=sys.stderr, flush=True)
        results[name] = fn(args.quick)
        if not args.json:
            _print_figures(results[name], "  ")
    if args.json:
        print_json(results)
    return 0


def _print_figures(figures: dict, indent: str) -> None:
    for key, value in figures.items():
        if isinstance(value, dict):
            print(f"{indent}{key}")
            _print_figures(value, indent + "  ")
        elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            print(f"{indent}{key}")
            for line in value:
                print(f"{indent}  {line}", flush=True)
        else:
            shown = f"{value:.4g}" if isinstance(value, float) else value
            print(f"{indent}{key:<44} {shown}", flush=True)
