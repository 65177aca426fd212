"""``armloop hil``: the generated C against the integer reference on a target, bit for bit."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from armloop.codegen.firmware_build import (
    WIRING_BOARD_ORDER,
    board_names,
    load_board,
    wired_board,
)
from armloop.hil.scenarios import plan_scenarios, run_scenario, write_report
from armloop.hil.targets.native_control import NativeControl, SanitizedControl, check_target
from armloop.hil.targets.pil import (
    check_pil,
    pil_supported,
    pil_target,
    rate_text,
    require_supported,
)
from armloop.host.app.commands._common import (
    Ranged,
    add_model_argument,
    add_output,
    add_subcommand,
    model_from_args,
    print_json,
)
from armloop.host.link.messages import WINDOW
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError


def _native(model: ArmModel):

    return NativeControl(model)


def _native_sanitized(model: ArmModel):

    return SanitizedControl(model)


def _simavr(model: ArmModel):
    """The emulated Uno: closed-loop scenarios (``armloop.hil.scenarios``), not a vector target."""
    return None


#: Target name -> factory of a ``armloop.hil.targets.native_control.ControlTarget``. The
#: simavr and serial targets of the HIL rig register here too (``simavr`` runs the
#: closed-loop scenarios and the PIL vectors; ``native-board`` and ``serial`` the PIL
#: vectors, ``armloop.hil.targets.pil``).
TARGETS: dict[str, Callable[[ArmModel], object]] = {
    "native": _native,
    "native-sanitized": _native_sanitized,
    "simavr": _simavr,
    "native-board": lambda model: None,
    "serial": lambda model: None,
}
#: Control-step vectors through the link by default, per PIL target.
PIL_VECTORS = {"native-board": 20_000, "simavr": 4_000, "serial": 4_000}
VECTORS = Ranged(1, 10_000_000, "", "every vector and its result are held in memory",
                 integer=True)
WINDOW_STEPS = Ranged(1, WINDOW, "", "the link's window: the board holds at most "
                      f"{WINDOW} PIL steps in flight", integer=True)
SEED = Ranged(0, 2 ** 32 - 1, "", "the random generator takes a non-negative 32-bit seed",
              integer=True)


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "hil",
        help="run the generated C on a target against the integer reference (0 LSB)",
        description="Generate the control step for the arm, build it for the target, run "
        "random and edge vectors through every generated function and count the results "
        "that differ from the Python integer reference. Exit 1 on any mismatch. With "
        "--target simavr: build the firmware, run the closed-loop scenarios on the emulated "
        "board (Uno or Mega, --board) with the plant co-simulated at its pins, and compare "
        "each tick with the Python prediction (within one encoder count), and run PIL "
        "vectors through the real ELF; the scenarios' moves, times and bands are derived "
        "from the arm, and what it cannot run is listed as skipped with the reason "
        "(docs/hil.md). "
        "PIL (--target native-board, simavr, serial --port PORT): the control step of the "
        "product firmware through PIL_STEP frames, every result compared with the integer "
        "reference; the board is put LIMP (torque cut) for the run and holds again after. "
        "PIL reaches arms of at most 3 joints. Without --port the serial target is skipped "
        "(exit 0) and says so.",
        example="armloop hil examples/seed_arm.toml --target native --vectors 100000 --json",
    )
    add_model_argument(p)
    p.add_argument("--target", default="native", choices=sorted(TARGETS),
                   help="where to run (default native: host shared library)")
    p.add_argument("--vectors", type=VECTORS, default=None,
                   help="vectors per function (default 100000; PIL: 20000 on native-board, "
                   "4000 on simavr and serial)")
    p.add_argument("--port", default=None,
                   help="serial: the port of a board running this model's firmware")
    p.add_argument("--board", default=None, metavar="BOARD", choices=board_names(),
                   help="simavr, native-board: the board the firmware is built for and "
                   f"emulated ({', '.join(board_names())}; default: the first of "
                   f"{', '.join(WIRING_BOARD_ORDER)} the arm's pins fit, the uno for an arm "
                   "without pins)")
    p.add_argument("--limp-ok", action="store_true",
                   help="serial: confirm that the real arm may go limp (torque cut) during the "
                   "PIL run — support it or rest it at a mechanical stop first")
    p.add_argument("--window", type=WINDOW_STEPS, default=None,
                   help="PIL steps in flight, 1..8 (default 8 on native-board, 2 behind a "
                   "UART: its 64-byte receive ring)")
    p.add_argument("--seed", type=SEED, default=1, help="random seed of the vectors")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--scenario", action="append", default=None, metavar="NAME",
                   help="simavr: run only this closed-loop scenario (repeatable; default all)")
    add_output(p, "--report", folder=True, metavar="DIR", default=None,
                   help="simavr: write report.md and a plot per scenario into DIR")
    p.set_defaults(func=run)


def _run_simavr(args: argparse.Namespace, model: ArmModel) -> int:


    board = load_board(args.board)
    scenarios, skipped = plan_scenarios(model, args.scenario)
    if not scenarios:
        reasons = sorted(set(skipped.values()))
        raise ArmloopError(f"no closed-loop scenario can run on {model.name}: "
                           + "; ".join(reasons))
    pil = _pil_part(args, model, "simavr")
    t0 = time.perf_counter()
    results = [run_scenario(model, sc, board.name) for sc in scenarios]
    wall = time.perf_counter() - t0
    summaries = [r.summary() for r in results]
    md = write_report(results, args.report, skipped) if args.report and results else None
    failed = [s["scenario"] for s in summaries if s["verdict"] != "PASS"]
    if pil.get("mismatches") or not pil.get("float_budget", {}).get("within", True):
        failed.append("pil")
    emulated = sum(s["emulated_s"] for s in summaries)
    if args.json:
        print_json({"model": model.name, "model_hash": model.model_hash(), "target": "simavr",
                    "board": board.name, "mcu": board.mcu, "scenarios": summaries,
                    "skipped": skipped, "failed": failed, "wall_s": round(wall, 2),
                    "emulated_s": round(emulated, 3), "report": str(md) if md else None,
                    "pil": pil, "functions": pil.get("functions", {})})
    else:
        print(f"{model.name} on simavr (emulated {board.description}, plant at the pins) "
              "against the Python prediction:")
        for note in results[0].wiring_notes if results else ():
            print(f"  wiring for the rig: {note}")
        for s in summaries:
            f = s["figures"]
            print(f"  {s['scenario']:16s} {s['verdict']}  {s['ticks']:5d} ticks  "
                  f"max Δcount {f['max_count_diff']}  max Δduty {f['max_duty_diff']}  "
                  f"{s['emulated_s']:.2f} s emulated in {s['wall_s']:.1f} s "
                  f"(+{s['predict_wall_s']:.1f} s prediction)")
        for name, why in skipped.items():
            print(f"  {name:16s} skipped: {why}")
        print(f"emulated {emulated:.1f} s in {wall:.1f} s of wall time")
        _print_pil(pil, f"  PIL (the real ELF, emulated {board.name}): ")
        if md:
            print(f"report: {md}")
        ran = "every scenario run" if skipped else "every scenario"
        print(f"PASS: {ran} within one count of the prediction at every tick"
              if not failed else f"FAIL: {', '.join(failed)}")
    return 0 if not failed else 1


def run(args: argparse.Namespace) -> int:

    if args.port and args.target != "serial":
        raise ArmloopError("--port is for --target serial")
    if args.target == "serial" and not args.port:
        if args.json:
            print_json({"target": "serial", "skipped": "no port given"})
        else:
            print("serial: skipped: no port given (--port PORT: a board running this "
                  "model's firmware)")
        return 0
    if args.target == "serial" and not args.limp_ok:
        raise ArmloopError(
            "PIL on a real board puts it LIMP (torque cut) for the run, so a loaded arm "
            "would drop: support the arm or rest it at a stop, then add --limp-ok")
    model = model_from_args(args)
    if args.board and args.target not in ("simavr", "native-board"):
        raise ArmloopError("--board is for --target simavr and native-board (the serial "
                           "target is whatever board is on the port)")
    args.board = args.board or wired_board(model)
    if args.target == "simavr":
        return _run_simavr(args, model)
    if args.report or args.scenario:
        raise ArmloopError("--report and --scenario are for --target simavr")
    if args.target in PIL_VECTORS:
        return _run_pil(args, model)
    args.vectors = args.vectors or 100_000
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


# ----------------------------------------------------------------------------- PIL


def _pil_part(args: argparse.Namespace, model: ArmModel, target: str) -> dict:
    """PIL vectors through the link on ``target`` (``armloop.hil.targets.pil.check_pil``), or
    why not."""

    if not pil_supported(model.n):
        return {"skipped": f"{model.n} joints: PIL frames carry arms of at most 3 joints"}
    vectors = args.vectors or PIL_VECTORS[target]
    with pil_target(model, target, args.port, args.window, board=args.board) as pil:
        return check_pil(pil, model, vectors, args.seed)


def _print_pil(pil: dict, head: str) -> None:

    if "skipped" in pil:
        print(f"{head}skipped: {pil['skipped']}")
        return
    print(f"{head}{rate_text(pil['stats'])}, window {pil['window']}")
    for name, r in pil["functions"].items():
        print(f"    {name:26s} {r['vectors']:8d} vectors  {r['mismatches']:6d} mismatches")
    kinds = ", ".join(f"{k} {v['vectors']}" for k, v in pil["kinds"].items())
    print(f"    control-step vectors by kind: {kinds}")
    print(f"    not reachable over PIL (native tier): {', '.join(pil['not_over_pil'])}")
    fb = pil.get("float_budget")
    if fb and fb.get("poses"):
        errs = ", ".join(f"{e:.2e}/{b:.2e}" for e, b in zip(fb["max_error_nm"], fb["budget_nm"],
                                                            strict=True))
        print(f"    gravity vs the float model, max error/budget (N·m): {errs} — "
              + ("within" if fb["within"] else "OVER BUDGET"))


def _run_pil(args: argparse.Namespace, model: ArmModel) -> int:

    if not pil_supported(model.n):
        try:
            require_supported(model)
        except ArmloopError as exc:
            why = str(exc)
        if args.json:
            print_json({"model": model.name, "target": args.target, "skipped": why})
        else:
            print(f"{args.target}: skipped: {why}")
        return 0
    pil = _pil_part(args, model, args.target)
    bad = pil["mismatches"] + (0 if pil.get("float_budget", {}).get("within", True) else 1)
    if args.json:
        print_json({"model": model.name, "model_hash": model.model_hash(),
                    "target": args.target, "functions": pil["functions"], "mismatches": bad,
                    "pil": pil})
    else:
        print(f"{model.name} on {args.target} (PIL through the link):")
        _print_pil(pil, "  ")
        print("PASS: 0 LSB against the integer reference" if bad == 0 else
              f"FAIL: {bad} mismatching vectors")
    return 0 if bad == 0 else 1
