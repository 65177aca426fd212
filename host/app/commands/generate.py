"""``armloop generate``: the fixed-point C sources, header and format report of a model."""

from __future__ import annotations

import argparse

from armloop.codegen.render import generate
from armloop.host.app.commands._common import (
    add_model_argument,
    add_output,
    add_subcommand,
    model_from_args,
)


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "generate",
        help="render the control step C, header and fixed-point report for an arm",
        description="Choose the fixed-point formats from the model's ranges and render "
        "armloop_model.h, armloop_control.c (integer control step), armloop_control_float.c "
        "(float version for comparisons), trig_table.inc and codegen_report.md into DIR. "
        "Files are written atomically: on any error nothing is written.",
        example="armloop generate examples/seed_arm.toml --out build/gen",
    )
    add_model_argument(p)
    add_output(p, "--out", folder=True, required=True, metavar="DIR",
               help="output folder (created if missing)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    model = model_from_args(args)
    paths = generate(model, args.out)
    print(f"generated {len(paths)} files for '{model.name}' ({model.model_hash()[:16]}) "
          f"in {args.out}:")
    for p in paths:
        print(f"  {p.name}")
    return 0
