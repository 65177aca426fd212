"""``armloop flash``: build the firmware for a board and write it through the bootloader
with avrdude (verified), to a real board on ``--port`` or, without one, to the simavr
rig's emulated board: the Uno's flash through Optiboot, or, for the Mega (the rig runs
the ATmega2560 in application mode only), the hex stored as the program the emulated
port runs from reset (docs/hil.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from armloop.codegen.firmware_build import board_names, build_firmware, load_board, wired_board
from armloop.hil.flash import flash_emulated, flash_port, store_emulated
from armloop.hil.simavr_rig import BOARD_MODE_MCU
from armloop.host.app.commands._common import (
    BAUD,
    add_input,
    add_model_argument,
    add_output,
    add_subcommand,
    model_from_args,
    print_json,
)
from armloop.host.link.port import check_free


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "flash",
        help="build the firmware and flash it with avrdude (real port or the emulated board)",
        description="Build the model's firmware for the board (as armloop build does) and "
        "write it through the Optiboot bootloader with avrdude -c arduino, which reads it "
        "back to verify. With --port the board on that serial port is flashed (opening the "
        "port resets a Uno into its bootloader). Without --port the simavr rig's emulated "
        "board is flashed: an emulated Uno runs Optiboot, resets when avrdude opens its pty "
        "and keeps its flash in a file (--flash-file, default emulated-uno/flash.bin in the "
        "build cache), so the program is still there the next time the rig starts; the "
        "emulated Mega has no bootloader in the rig, so its program is stored as the hex "
        "the emulated port runs from reset (default emulated-atmega2560/firmware.hex). "
        "--hex flashes a given Intel hex file instead of building.",
        example="armloop flash examples/seed_arm.toml --port /dev/ttyACM0",
    )
    add_model_argument(p)
    p.add_argument("--port", metavar="PORT",
                   help="serial port of a real board (default: the emulated Uno)")
    p.add_argument("--board", default=None, metavar="BOARD", choices=board_names(),
                   help=f"target board ({', '.join(board_names())}; default: the board the "
                   "arm's pins are wired for, the uno for an arm without pins)")
    add_input(p, "--hex", metavar="FILE", help="flash this Intel hex file, do not build")
    p.add_argument("--baud", type=BAUD, default=115200,
                   help="bootloader baud rate for a real port (default: 115200, Optiboot)")
    add_output(p, "--flash-file", metavar="FILE",
                   help="the emulated board's stored program: the Uno's flash image (default: "
                        "emulated-uno/flash.bin in the build cache, ~/.cache/armloop), the "
                        "Mega's hex (default: emulated-atmega2560/firmware.hex there)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=run)


def _hex_for(args: argparse.Namespace) -> tuple[Path, dict]:
    if args.hex:
        return Path(args.hex), {"built": False}

    model = model_from_args(args)
    fw = build_firmware(model, args.board)
    return fw.hex, {"built": True, "model": model.name, "model_hash": model.model_hash(),
                    **fw.as_dict()}


def run(args: argparse.Namespace) -> int:

    if args.port is None or args.board is None:
        model = model_from_args(args)  # a bad model file fails before anything runs
        args.board = args.board or wired_board(model)
    board = load_board(args.board)
    hex_path, info = _hex_for(args)
    if args.port:
        # avrdude takes no lock: a stream or monitor on the port would lose its board to
        # the bootloader in the middle of a session
        check_free(args.port)
        mega = args.board == "mega"  # the Mega 2560's bootloader speaks STK500v2
        res = flash_port(hex_path, args.port, baud=args.baud, mcu="m2560" if mega else "m328p",
                         programmer="wiring" if mega else "arduino")
    elif board.mcu == BOARD_MODE_MCU:
        res = flash_emulated(hex_path, args.flash_file)
    else:
        res = store_emulated(hex_path, board.mcu, board.flash, args.flash_file)
    report = {**info, **res.as_dict(), "board": board.name,
              "through_bootloader": not res.emulated or board.mcu == BOARD_MODE_MCU}
    if args.json:
        print_json(report)
    elif not res.emulated:
        print(f"flashed {res.hex} to {res.port}: {res.bytes_written} bytes written, "
              f"{res.bytes_verified} verified in {res.seconds:.1f} s")
    elif board.mcu == BOARD_MODE_MCU:
        print(f"flashed {res.hex} to the emulated {board.name} ({res.flash_file}) through "
              f"Optiboot: {res.bytes_written} bytes written, {res.bytes_verified} verified in "
              f"{res.seconds:.1f} s")
    else:
        print(f"stored {res.hex} as the emulated {board.name}'s program ({res.flash_file}): "
              f"{res.bytes_written} bytes, {res.bytes_verified} read back; the rig has no "
              f"bootloader for the {board.mcu}, so `--port emulated` runs it from reset "
              "(application mode)")
    return 0
