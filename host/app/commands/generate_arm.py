"""``armloop generate-arm``: a seeded random arm, wired to a board, as an arm file."""

from __future__ import annotations

import argparse

from armloop.codegen.arm_generator import BOARDS, generated_arm_dict
from armloop.host.app.commands._common import Ranged, add_output, add_subcommand
from armloop.host.model.arm import MAX_JOINTS, model_from_dict
from armloop.host.model.files import write_text_atomic
from armloop.host.model.generator import toml_text

JOINTS = Ranged(1, MAX_JOINTS, "", "the format's joints", integer=True)
SEED = Ranged(0, 2**32 - 1, "", "a 32-bit seed", integer=True)


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "generate-arm",
        help="write a random valid arm (seeded) wired to a board, to try the pipeline on",
        description="Draw an arm from a seed (the same seed gives the same file): 1 to 6 "
        "joints, links, masses and inertias over realistic ranges, quadrature encoders of "
        "8-16 bits and potentiometers of 8-12, asymmetric limits, drives that brake the "
        "arm at its a_max, a control rate from 100 Hz up to what the board's CPU sustains, "
        "gains the sampled-loop analysis finds stable with margins (armloop analyze shows "
        "them), quadrature joints homed at rest at 0°, and pins from the board's file "
        "(docs/arm-format.md, \"Generated arms\").",
        example="armloop generate-arm --seed 7 --joints 3 --board mega -o arm.toml",
    )
    p.add_argument("--seed", type=SEED, required=True, help="the seed (a whole number)")
    p.add_argument("--joints", type=JOINTS, default=None,
                   help=f"joints, 1 to {MAX_JOINTS} (default: drawn from the seed)")
    p.add_argument("--board", choices=BOARDS, default=None,
                   help="the board to wire it to (default: drawn from the seed; the mega "
                   "beyond four joints)")
    add_output(p, "-o", "--out", required=True, metavar="ARM.toml",
               help="the arm file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    data, board = generated_arm_dict(args.seed, args.joints, args.board)
    model = model_from_dict(data, str(args.out))  # the file loads as written
    kinds = ", ".join(f"{j.encoder.kind} {j.encoder.bits} bits" for j in model.joints)
    write_text_atomic(args.out, toml_text(
        data, f"armloop generate-arm --seed {args.seed} --joints {model.n} --board {board}\n"
              f"build it with: armloop build {args.out} --board {board}"))
    print(f"wrote {args.out}: '{model.name}', {model.n} joint{'s' * (model.n > 1)} "
          f"({kinds}) at {model.control.rate_hz:g} Hz, wired to the {board}")
    print(f"next: armloop build {args.out} --board {board}")
    return 0
