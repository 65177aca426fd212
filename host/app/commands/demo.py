"""``armloop demo``: the main job, end to end, with plots and a Markdown report."""

from __future__ import annotations

import argparse
from pathlib import Path

from armloop.host.app.commands._common import add_output, add_subcommand, model_path
from armloop.host.app.demo import run_demo
from armloop.host.model.arm import load_model
from armloop.host.model.resources import example

DEFAULT_MODEL = example("seed_arm")


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "demo",
        help="run the pipeline end to end and write a report",
        description="Run armloop end to end on an arm (the seed arm by default): reproduce "
        "the seed article's figures, plan its moves with every profile, compare joint- and "
        "task-space paths, simulate the closed loop with the arm's non-idealities, analyse "
        "the loop, generate and build the firmware, check it bit for bit natively, then "
        "flash the emulated Uno, stream the seed's moves with the arm simulated at its pins "
        "and compare with the model; PNG plots and report.md are written to --out.",
        example="armloop demo --out out/demo && xdg-open out/demo/report.md",
    )
    p.add_argument("model", nargs="?", default=str(DEFAULT_MODEL), metavar="ARM.toml",
                   type=model_path(),
                   help="arm description (default: examples/seed_arm.toml)")
    add_output(p, "--out", folder=True, default="out/demo",
               help="output folder (default out/demo)")
    p.add_argument("--port", help="run the last step on a real board at PORT (flashed with "
                   "avrdude) instead of the emulated Uno")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    model = load_model(args.model)
    report = run_demo(model, Path(args.out), quiet=args.quiet, port=args.port)
    print(f"report: {report}")
    return 0
