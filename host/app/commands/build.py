"""``armloop build``: generate the model's C, compile the whole firmware for a board,
print flash and RAM against the board's budget and the control tick's worst cycles."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from armloop.codegen.encoder_rate import check_encoder_rates
from armloop.codegen.firmware_build import (
    build_firmware,
    check_isr_code,
    cpu_budget,
    load_board,
    publish_firmware,
    wired_board,
)
from armloop.codegen.streaming import streaming_figures
from armloop.codegen.toolchain import ToolMissing, build_dir
from armloop.hil.runtime_sim import measure_model
from armloop.host.app.commands._common import (
    add_model_argument,
    add_output,
    add_subcommand,
    model_from_args,
    print_json,
    warn,
)
from armloop.host.model.errors import ArmloopError


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "build",
        help="build the firmware for a board: generate, compile, check budgets and the ISR",
        description="Render the model's fixed-point control code and the runtime's board "
        "header (pins, timers, limits), compile the whole firmware with avr-gcc -Wall "
        "-Wextra -Werror -Os into an ELF and an Intel hex, and print flash and RAM against "
        "the board's budget (exit 2 when over). The control tick's call graph is checked "
        "for float and division routines, and on the Uno and Nano the firmware runs a move "
        "on the emulated ATmega328P (simavr) to measure the tick's worst cycles. Pins that "
        "clash with the UART, Timer1 (the control timer) or each other are refused, naming "
        "them. A control rate at which the tick (measured, or estimated from measured "
        "figures, the link's interrupts included) would take more than 80 % of the period "
        "is refused, naming the highest rate that fits. Boards: firmware/boards/*.toml; "
        "wiring: docs/wiring.md.",
        example="armloop build examples/seed_arm.toml --board uno --out build/seed-uno",
    )
    add_model_argument(p)
    p.add_argument("--board", default=None, metavar="BOARD",
                   help="target board: uno, nano or mega (default: the first of uno, nano, "
                   "mega the arm's pins fit; uno for an arm without pins)")
    add_output(p, "--out", folder=True, metavar="DIR",
               help="folder for the generated sources, ELF and hex, left as it was when the "
               "build fails (default: firmware-<model>-<board> in the build cache, "
               "~/.cache/armloop)")
    p.add_argument("--no-measure", dest="measure", action="store_false",
                   help="skip the simavr measurement of the control tick")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    model = model_from_args(args)
    board = load_board(args.board or wired_board(model))
    out = Path(args.out) if args.out else build_dir() / f"firmware-{model.name}-{board.name}"
    # Built in the build cache and copied into --out only once every check has passed: a
    # build that fails (over budget, a forbidden routine in the tick) leaves --out as it was.
    cpu_budget(model, board)  # a rate the estimate already refuses: before compiling
    check_encoder_rates(model)  # edges faster than the decoder follows
    fw = build_firmware(model, board)
    isr = check_isr_code(fw.elf)
    report: dict[str, Any] = {"model": model.name, "model_hash": model.model_hash(),
                              "out": str(out), **fw.as_dict(),
                              "isr_check": {"forbidden": isr["forbidden"],
                                            "indirect_calls": isr["indirect"],
                                            "allocators": isr["allocators"],
                                            "reachable": len(isr["reachable"])}}
    streaming = streaming_figures(model, board)
    report["streaming"] = streaming.as_dict()
    problems = []
    if isr["forbidden"] or isr["indirect"]:
        problems.append("the control tick reaches " + ", ".join(
            isr["forbidden"] + (["an indirect call"] if isr["indirect"] else [])))
    if isr["allocators"]:
        problems.append("the firmware links " + ", ".join(isr["allocators"]))
    if args.measure and board.mcu == "atmega328p":

        try:
            report["isr"] = measure_model(model, board=board.name)
        except ToolMissing as exc:
            report["isr"] = {"skipped": str(exc)}
    elif args.measure:
        report["isr"] = {"skipped": f"the simavr rig emulates the ATmega328P, not the "
                                    f"{board.mcu}"}
    measured = report.get("isr", {}).get("worst_cycles")
    report["cpu"] = cpu_budget(model, board, measured)  # BudgetError beyond the limit
    if fw.queue_depth < 2:  # a lone slot is never refilled while its piece runs
        problems.append(
            f"the {board.name}'s RAM leaves a piece queue of {fw.queue_depth} slot beside "
            f"the firmware and its measured stack reserve ({board.stack_reserve} B), and "
            f"one slot cannot be refilled while its piece runs, so no move of more than "
            f"one piece streams; drive fewer joints from this board or use the Mega")
    if not problems:
        fw = publish_firmware(fw, out)
        report.update(elf=str(fw.elf), hex=str(fw.hex))
    else:
        report["out"] = None
    if args.json:
        print_json(report)
    else:
        _print(report)
    if streaming.warning():
        warn(streaming.warning())
    if problems:
        raise ArmloopError("; ".join(problems) + f" (nothing written to {out})")
    return 0


def _print(r: dict[str, Any]) -> None:
    print(f"armloop build: {r['model']} for the {r['board']}  (model hash {r['model_hash'][:16]}…)")
    print(f"  {r['elf']}\n  {r['hex']}")
    print(f"  flash {r['flash_bytes']:>7} / {r['flash_budget']} bytes ({r['flash_share']:.1%})")
    print(f"  RAM   {r['ram_bytes']:>7} / {r['ram_budget']} bytes ({r['ram_share']:.1%}; "
          "static, the stack reserve excluded)")
    st = r["streaming"]
    if st["min_piece_ticks"] is None:
        print(f"  piece queue: {r['queue_depth']} slots; {st['problem']}")
    else:
        print(f"  piece queue: {r['queue_depth']} slots of {st['slot_bytes']} bytes (the most "
              f"the firmware's RAM leaves within {st['ram_budget']} bytes); shortest "
              f"piece streamed {st['min_piece_ticks']} ticks ({st['min_piece_ms']:.0f} ms; a "
              f"slot refills within {st['refill_ms']:.0f} ms)")
    c = r["isr_check"]
    ok = not (c["forbidden"] or c["indirect_calls"] or c["allocators"])
    print(f"  control tick: {c['reachable']} routines reachable, "
          + ("no float, no division, no allocation" if ok else "PROBLEM (see below)"))
    cpu = r["cpu"]
    print(f"  CPU: the tick {cpu['source']} at {cpu['tick_cycles']} cycles with the link's "
          f"interrupts, {cpu['share']:.1%} of the {cpu['period_cycles']}-cycle period"
          + (f" (above the {cpu['target_share']:.0%} target)"
             if cpu["share"] > cpu["target_share"] else ""))
    isr = r.get("isr")
    if isr and "skipped" not in isr:
        print(f"  control tick on simavr: worst {isr['worst_cycles']} cycles "
              f"({isr['cpu_share']:.1%} of a {isr['rate_hz']:g} Hz tick of "
              f"{isr['tick_cycles']}), mean {isr['mean_cycles']:.0f}, overruns "
              f"{isr['overruns']}, over {isr['ticks']} ticks of a degree-{isr['piece_degree']} "
              "move")
    elif isr:
        print(f"  control tick cycles: not measured ({isr['skipped']})")
