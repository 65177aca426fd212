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


def _simavr(model: ArmModel):
    """The emulated Uno: closed-loop scenarios (``hil.scenarios``), not a vector target."""
    return None


#: Target name -> factory of a ``hil.native_control.ControlTarget``. The simavr and serial
#: targets of the HIL rig register here too (``simavr`` runs the closed-loop scenarios).
TARGETS: dict[str, Callable[[ArmModel], object]] = {
    "native": _native,
    "native-sanitized": _native_sanitized,
    "simavr": _simavr,
}


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "hil",
        help="run the generated C on a target against the integer reference (0 LSB)",
        description="Generate the control step for the arm, build it for the target, run "
        "random and edge vectors through every generated function and count the results "
        "that differ from the Python integer reference. Exit 1 on any mismatch. With "
        "--target simavr: build the firmware, run the closed-loop scenarios on the emulated "
        "Uno with the plant co-simulated at its pins, and compare each tick with the Python "
        "prediction (within one encoder count); exit 1 if a scenario fails.",
        example="armloop hil examples/seed_arm.toml --target native --vectors 100000 --json",
    )
    add_model_argument(p)
    p.add_argument("--target", default="native", choices=sorted(TARGETS),
                   help="where to run (default native: host shared library)")
    p.add_argument("--vectors", type=int, default=100_000,
                   help="vectors per function (default 100000)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the vectors")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--scenario", action="append", default=None, metavar="NAME",
                   help="simavr: run only this closed-loop scenario (repeatable; default all)")
    p.add_argument("--report", metavar="DIR", default=None,
                   help="simavr: write report.md and a plot per scenario into DIR")
    p.set_defaults(func=run)


def _run_simavr(args: argparse.Namespace, model: ArmModel) -> int:
    import time

    from hil.scenarios import run_all, write_report

    t0 = time.perf_counter()
    results = run_all(model, args.scenario)
    wall = time.perf_counter() - t0
    summaries = [r.summary() for r in results]
    md = write_report(results, args.report) if args.report else None
    failed = [s["scenario"] for s in summaries if s["verdict"] != "PASS"]
    emulated = sum(s["emulated_s"] for s in summaries)
    if args.json:
        print_json({"model": model.name, "model_hash": model.model_hash(), "target": "simavr",
                    "scenarios": summaries, "failed": failed, "wall_s": round(wall, 2),
                    "emulated_s": round(emulated, 3), "report": str(md) if md else None})
    else:
        print(f"{model.name} on simavr (emulated Uno, plant at the pins) against the "
              "Python prediction:")
        for note in results[0].wiring_notes if results else ():
            print(f"  wiring for the rig: {note}")
        for s in summaries:
            f = s["figures"]
            print(f"  {s['scenario']:16s} {s['verdict']}  {s['ticks']:5d} ticks  "
                  f"max Δcount {f['max_count_diff']}  max Δduty {f['max_duty_diff']}  "
                  f"{s['emulated_s']:.2f} s emulated in {s['wall_s']:.1f} s "
                  f"(+{s['predict_wall_s']:.1f} s prediction)")
        print(f"emulated {emulated:.1f} s in {wall:.1f} s of wall time")
        if md:
            print(f"report: {md}")
        print("PASS: every scenario within one count of the prediction at every tick"
              if not failed else f"FAIL: {', '.join(failed)}")
    return 0 if not failed else 1


def run(args: argparse.Namespace) -> int:
    from hil.native_control import check_target

    if args.vectors < 1:
        raise ArmloopError(f"--vectors must be >= 1, got {args.vectors}")
    model = model_from_args(args)
    if args.target == "simavr":
        return _run_simavr(args, model)
    if args.report or args.scenario:
        raise ArmloopError("--report and --scenario are for --target simavr")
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
