"""``armloop seed-check``: every figure of the seed article, recomputed and compared."""

from __future__ import annotations

import argparse

from armloop.host.app.commands._common import add_subcommand, print_json
from armloop.host.app.seedcheck import run_all


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "seed-check",
        help="recompute the seed article's figures and compare",
        description="Recompute every figure the seed article prints with armloop's model "
        "and print it beside the seed's value. Exits 1 if any figure disagrees.",
        example="armloop seed-check --json | jq '.[] | select(.ok == false)'",
    )
    p.add_argument("--json", action="store_true", help="machine-readable list of figures")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    results = run_all()
    if args.json:
        print_json([
            {"figure": r.figure, "value": r.value, "seed": r.seed, "ok": r.ok,
             "tolerance": r.tolerance, "description": r.description}
            for r in results
        ])
    else:
        width = max((len(r.figure) for r in results), default=10)
        for r in results:
            mark = "ok  " if r.ok else "FAIL"
            print(f"{mark} {r.figure:<{width}}  model {r.value:>12.6g}  seed {r.seed:>12.6g}"
                  f"   {r.description}")
        bad = sum(not r.ok for r in results)
        print(f"\n{len(results) - bad} of {len(results)} seed figures reproduced")
    return 1 if any(not r.ok for r in results) else 0
