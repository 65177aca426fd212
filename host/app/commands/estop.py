"""``armloop estop``: emergency-stop the board and confirm that it took the stop.

Sends ``ESTOP`` three times as soon as the port is open, then again after the handshake,
and waits for the board to report fault ``ESTOP`` (:func:`armloop.host.link.estop.
emergency_stop`): every joint decelerates at its ``a_max`` to rest and the board holds the
pose with gravity feed-forward until a ``--clear-fault``. Exit 0 when the board reports
it, 1 when it does not. A port held by another program is still used: the stop matters
more than the lock.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from armloop.hil.ports import board_port, link_options
from armloop.host.app.commands._common import (
    Ranged,
    add_link_arguments,
    add_model_argument,
    add_subcommand,
    check_restart,
    model_from_args,
    print_json,
    remember_board,
    warn,
)
from armloop.host.link.estop import CONFIRM_TIMEOUT_S, EstopUnconfirmedError, emergency_stop
from armloop.host.link.messages import model_hash_prefix
from armloop.host.link.port import PortInUseError, open_port
from armloop.host.link.resets import reset_cause_text
from armloop.host.link.session import POLL_S, BoardLink


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "estop",
        help="emergency stop: ESTOP to the board, and wait until it reports fault ESTOP",
        description="Send ESTOP to the board three times the moment the port is open, "
        "open a session and send it three times again (an Uno that the open reset was in "
        "its bootloader), then wait for the board to report fault ESTOP: it holds the pose "
        "it commanded at that instant with gravity feed-forward (torque stays on; for a "
        "controlled stop press Ctrl-C once in `armloop stream`) until `armloop stream ... "
        "--clear-fault`. A fault latched "
        "before (LINK_LOSS, left by the last host) is replaced by ESTOP, so that only an "
        "explicit --clear-fault releases the arm. Exit 0 when confirmed, 1 when the board "
        "did not confirm it. A port another program holds is used anyway. Use --no-reset "
        "so the open does not reset an Uno (docs/serial-port.md).",
        example="armloop estop examples/seed_arm.toml --port /dev/ttyACM0 --no-reset",
    )
    add_model_argument(p)
    add_link_arguments(p)
    p.add_argument("--timeout", type=Ranged(0.1, 60.0, "s", "a stop is confirmed within "
                                            "a few ticks"),
                   default=CONFIRM_TIMEOUT_S, metavar="S",
                   help=f"wait this long for the board's report (default {CONFIRM_TIMEOUT_S:g})")
    p.add_argument("--json", action="store_true", help="machine-readable report")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    model = model_from_args(args)
    name = Path(args.model).name
    with board_port(args.port) as port:
        try:
            ser = open_port(port, args.baud, POLL_S, no_reset=args.no_reset)
        except PortInUseError as exc:
            warn(f"{exc.who}: sending ESTOP anyway, through the same port")
            ser = open_port(port, args.baud, POLL_S, no_reset=args.no_reset, exclusive=False)
        link = BoardLink(ser, None, name, port_name=port, **link_options(port))
        try:
            rep = emergency_stop(link, confirm_timeout=args.timeout)
            restart = check_restart(port, link) if link.banner is not None else None
            remember_board(port, link)
        finally:
            link.close()
    b = link.banner
    same_model = b is not None and b.model_hash == model_hash_prefix(model)
    if same_model:
        link.model = model  # the held pose in the arm's joints and degrees
    pose = link.held_pose_text()
    if b is not None and not same_model:
        warn(f"the board's firmware was generated from model {b.model_hash.hex()}, not from "
             f"{name}: its joints are shown in counts")
    if restart is not None:
        warn(restart.message(model, name))
    if args.json:
        info = rep.as_dict()
        info.update(model=model.name, pose=pose,
                    reset_cause=None if b is None else reset_cause_text(b.reset_cause),
                    restart=None if restart is None else restart.as_dict(model, name))
        print_json(info)
    elif rep.confirmed:
        before = (f" (fault {rep.replaced_fault}, latched before, was cleared so that "
                  f"ESTOP latches)" if rep.replaced_fault else "")
        print(f"ESTOP confirmed: the board on {port} reports fault {rep.fault} in state "
              f"{rep.state}" + (f" at tick {rep.tick}" if rep.tick is not None else "")
              + (f" (boot id {rep.boot_id})" if rep.boot_id is not None else "")
              + f"{before}; it holds {pose}"
              + (" without torque" if rep.state == "LIMP" else
                 " with gravity feed-forward")
              + f". `armloop stream {name} ... --clear-fault` releases it.")
    if not rep.confirmed:
        raise EstopUnconfirmedError(
            f"ESTOP sent {rep.sent} times to {port}, but the board did not report fault "
            f"ESTOP (last state {rep.state}, fault {rep.fault}"
            + (f": {rep.problem}" if rep.problem else "")
            + "). If the arm still moves, cut its power.")
    sys.stdout.flush()
    return 0
