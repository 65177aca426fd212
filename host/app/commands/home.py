"""``armloop home``: establish the arm's pose on the board (docs/safety.md, "Homing").

A search (the default) moves each joint that has a search method in ``[joint.homing]``
(``switch``, ``index``, ``hard_stop``), one at a time, slowly and at a bounded torque,
toward its reference; the board sets the joint's count there. ``--at-rest`` states that the
``rest`` joints are at their rest pose now (after the arm was put back there). Exit 0 when
the board reports the joints homed, non-zero with the reason otherwise.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from armloop.codegen.homing import search_speed, search_torque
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
from armloop.host.link.homing import SEARCHES, home
from armloop.host.link.session import BoardLink
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "home",
        help="home the arm: find each joint's reference (switch, index, hard stop), or "
             "state it is at rest",
        description="After a boot the board knows the pose of potentiometer joints and of "
        "joints declared to power up at rest ([joint.homing] method = \"rest\"); every "
        "other quadrature joint is unhomed and the board refuses to move the arm. This "
        "command searches each joint with a search method in turn: the joint moves slowly "
        "toward [joint.homing] direction with at most its search torque, the others hold "
        "with gravity feedforward, until its switch or index input reads active, or it "
        "stops against its hard stop; that angle is [joint.homing] position_deg. Support "
        "the arm and keep clear of it. With --at-rest, the rest joints are stated to be at "
        "their rest pose now (put the arm there first): after a reset with the arm moved, "
        "the host refuses to stream until this is done.",
        example="armloop home examples/seed_arm.toml --port /dev/ttyACM0 --at-rest",
    )
    add_model_argument(p)
    add_link_arguments(p)
    p.add_argument("--joints", metavar="NAMES",
                   help="comma-separated joint names (default: every joint the action "
                        "applies to)")
    p.add_argument("--at-rest", action="store_true",
                   help="state the rest joints are at their rest pose now, instead of a search")
    p.add_argument("--clear-fault", action="store_true",
                   help="clear a latched fault first (e.g. HOMING from a failed search)")
    p.add_argument("--timeout", type=Ranged(0.5, 3600.0, "s", "a search ends within its "
                                            "joint's whole travel"),
                   metavar="S", help="give up after this long (default: every search's whole "
                                     "travel at its speed, plus 5 s)")
    p.add_argument("--json", action="store_true", help="machine-readable report")
    p.set_defaults(func=run)


def joints_for(model: ArmModel, names: str | None, at_rest: bool) -> list[int]:
    """The joint indices to home: ``names`` (validated), else every one the action fits."""
    fits = [i for i, j in enumerate(model.joints) if j.encoder.kind == "quadrature" and (
        j.homing.method == "rest" if at_rest else j.homing.method in SEARCHES)]
    what = ("[joint.homing] method = \"rest\"" if at_rest else
            "a search method in [joint.homing] (method = \"switch\", \"index\" or \"hard_stop\")")
    if names is None:
        if not fits:
            raise ArmloopError(f"no joint of {model.name} has {what}"
                               + ("" if at_rest else "; for rest joints use --at-rest"))
        return fits
    out = []
    for nm in (x.strip() for x in names.split(",")):
        if nm not in model.joint_names:
            raise ArmloopError(f"--joints: no joint {nm!r} (joints: "
                               f"{', '.join(model.joint_names)})")
        i = model.joint_names.index(nm)
        if i not in fits:
            raise ArmloopError(f"--joints: joint {nm!r} does not have {what}")
        out.append(i)
    return out


def plan_text(model: ArmModel, joints: list[int], at_rest: bool) -> list[str]:
    lines = []
    for i in joints:
        j = model.joints[i]
        h = j.homing
        if at_rest:
            lines.append(f"  {j.name}: at rest at {math.degrees(h.position):g}°")
            continue
        toward = "negative" if h.direction < 0 else "positive"
        lines.append(f"  {j.name}: {h.method.replace('_', ' ')} toward {toward} angles at "
                     f"{math.degrees(search_speed(model, i)):.3g}°/s, at most "
                     f"{search_torque(model, i):.3g} N·m; found = "
                     f"{math.degrees(h.position):g}°")
    return lines


def run(args: argparse.Namespace) -> int:
    model = model_from_args(args)
    name = Path(args.model).name
    joints = joints_for(model, args.joints, args.at_rest)
    if not args.json:
        print(f"{model.name}: homing", file=sys.stderr)
        for line in plan_text(model, joints, args.at_rest):
            print(line, file=sys.stderr)
    with board_port(args.port) as port:
        link = BoardLink.open(port, model, name, baud=args.baud, no_reset=args.no_reset,
                              **link_options(port))
        try:
            restart = check_restart(port, link)
            if restart is not None and not args.json:
                warn(restart.message(model, name))
            remember_board(port, link)
            link.prepare(clear_fault=args.clear_fault)
            progress = None if args.json else (lambda t: print(f"  {t}", file=sys.stderr))
            rep = home(link, model, joints, args.at_rest, progress, args.timeout)
            remember_board(port, link, model, pose_lost=False)
        finally:
            link.close()
    if args.json:
        print_json(rep.as_dict() | {"model": model.name, "port": port})
    else:
        pose = ("" if rep.pose_deg is None else ": pose " + ", ".join(
            f"{n} {q:.2f}°" for n, q in zip(model.joint_names, rep.pose_deg, strict=True)))
        print(f"homed {', '.join(rep.joints)} in {rep.seconds:.2f} s; board "
              f"{rep.state}{pose}")
    return 0
