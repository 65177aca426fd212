"""``armloop hil``: the generated C against the integer reference on a target, bit for bit."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from host.commands._common import add_model_argument, add_subcommand, model_from_args, print_json
from host.errors import ArmloopError
from host.model import ArmModel


def _native(model: ArmModel):
    from hil.native_control import NativeControl

    return NativeControl(model)


def _native_sanitized(model: ArmModel):
    from hil.native_control import SanitizedControl

    return SanitizedControl(model)


#: Target name -> factory of a ``hil.native_control.ControlTarget``. The simavr and serial
#: targets of the HIL rig register here too.
TARGETS: dict[str, Callable[[ArmModel], object]] = {
    "native": _native,
    "native-sanitized": _native_sanitized,
}


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "hil",
        help="run the generated C on a target against the integer reference (0 LSB)",
        description="Generate the control step for the arm, build it for the target, run "
        "random and edge vectors through every generated function and count the results "
        "that differ from the Python integer reference. Exit 1 on any mismatch.",
        example="armloop hil examples/seed_arm.toml --target native --vectors 100000 --json",
    )
    add_model_argument(p)
    p.add_argument("--target", default="native", choices=sorted(TARGETS),
                   help="where to run (default native: host shared library)")
    p.add_argument("--vectors", type=int, default=100_000,
                   help="vectors per function (default 100000)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the vectors")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from hil.native_control import check_target

    if args.vectors < 1:
        raise ArmloopError(f"--vectors must be >= 1, got {args.vectors}")
    model = model_from_args(args)
    target = TARGETS[args.target](model)
    result = check_target(target, model, args.vectors, args.seed)
    bad = sum(r["mismatches"] for r in result.values())
    if args.json:
        print_json({"model": model.name, "model_hash": model.model_hash(),
                    "target": args.target, "functions": result, "mismatches": bad})
    else:
        print(f"{model.name} on {args.target}:")
        for name, r in result.items():
            print(f"  {name:26s} {r['vectors']:8d} vectors  {r['mismatches']:6d} mismatches")
        print("PASS: 0 LSB against the integer reference" if bad == 0 else
              f"FAIL: {bad} mismatching vectors")
    return 0 if bad == 0 else 1
