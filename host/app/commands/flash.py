"""``armloop flash``: build the firmware for a board and write it through the bootloader
with avrdude (``-c arduino``, verified), to a real board on ``--port`` or, without one,
to the emulated Uno of the simavr rig (docs/hil.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

from armloop.codegen.firmware_build import build_firmware
from armloop.hil.flash import flash_emulated, flash_port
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
from armloop.host.model.errors import ArmloopError


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "flash",
        help="build the firmware and flash it with avrdude (real port or the emulated Uno)",
        description="Build the model's firmware for the board (as armloop build does) and "
        "write it through the Optiboot bootloader with avrdude -c arduino, which reads it "
        "back to verify. With --port the board on that serial port is flashed (opening the "
        "port resets a Uno into its bootloader). Without --port the emulated Uno of the "
        "simavr rig is flashed: the rig runs Optiboot, resets when avrdude opens its pty "
        "and keeps its flash in a file (--flash-file, default emulated-uno/flash.bin in the "
        "build cache), "
        "so the program is still there the next time the rig starts. --hex flashes a given "
        "Intel hex file instead of building.",
        example="armloop flash examples/seed_arm.toml --port /dev/ttyACM0",
    )
    add_model_argument(p)
    p.add_argument("--port", metavar="PORT",
                   help="serial port of a real board (default: the emulated Uno)")
    p.add_argument("--board", default="uno", metavar="BOARD",
                   help="target board (default: uno); the emulated board is a Uno")
    add_input(p, "--hex", metavar="FILE", help="flash this Intel hex file, do not build")
    p.add_argument("--baud", type=BAUD, default=115200,
                   help="bootloader baud rate for a real port (default: 115200, Optiboot)")
    add_output(p, "--flash-file", metavar="FILE",
                   help="the emulated Uno's flash image (default: emulated-uno/flash.bin in the "
                        "build cache, ~/.cache/armloop)")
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

    if args.port is None and args.board != "uno":
        raise ArmloopError(f"the emulated board is a Uno; to flash a {args.board} give its "
                           "--port")
    if args.port is None:
        model_from_args(args)  # a bad model file fails before anything runs
    hex_path, info = _hex_for(args)
    if args.port:
        # avrdude takes no lock: a stream or monitor on the port would lose its board to
        # the bootloader in the middle of a session
        check_free(args.port)
        mega = args.board == "mega"  # the Mega 2560's bootloader speaks STK500v2
        res = flash_port(hex_path, args.port, baud=args.baud, mcu="m2560" if mega else "m328p",
                         programmer="wiring" if mega else "arduino")
    else:
        res = flash_emulated(hex_path, args.flash_file)
    report = {**info, **res.as_dict()}
    if args.json:
        print_json(report)
    else:
        where = f"the emulated Uno ({res.flash_file})" if res.emulated else res.port
        print(f"flashed {res.hex} to {where}: {res.bytes_written} bytes written, "
              f"{res.bytes_verified} verified in {res.seconds:.1f} s")
    return 0
