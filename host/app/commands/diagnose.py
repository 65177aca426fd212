"""``armloop diagnose``: delay or model? Run the same move at the control period and at half."""

from __future__ import annotations

import argparse
import math

from armloop.host.app.commands._common import (
    PAYLOAD_ERROR_KG,
    Ranged,
    add_model_argument,
    add_subcommand,
    model_from_args,
    parse_joint_values,
    payload_plant,
    print_json,
)
from armloop.host.model.tuning import IMPROVEMENT, SYMPTOMS, diagnose

MOVE = Ranged(-360, 360, "°", "one turn at most; the joint's limits are checked next")
HOLD = Ranged(0, 60, "s", "the hold is simulated twice, keeping every plant step; a minute "
              "shows any vibration or drift", lo_open=True)


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "diagnose",
        help="tell a delay problem from a model problem by halving the control period",
        description="The seed's experiment: simulate the same trapezoidal move and hold at "
        "the configured control period and at half of it (the computation delay keeps its "
        "fraction of the period). For each joint the dominant symptom — residual vibration, "
        "steady-state error or peak tracking error, whichever is largest against a floor of "
        "two encoder counts — is compared: if it at least halves, the cause is delay; if "
        "not, it is the model (friction, backlash, flexibility, a wrong mass).",
        example="armloop diagnose examples/seed_arm.toml --joint elbow --move-deg 20",
    )
    add_model_argument(p)
    p.add_argument("--joint", metavar="NAME", help="the joint that moves (default: the first)")
    p.add_argument("--move-deg", type=MOVE, default=20.0,
                   help="size of the move in degrees (default 20)")
    p.add_argument("--hold", type=HOLD, default=1.5,
                   help="seconds at rest after the move (default 1.5)")
    p.add_argument("--pose", metavar="Q1,Q2,..", help="start pose (default: all 0)")
    p.add_argument("--deg", action="store_true", help="--pose is in degrees")
    p.add_argument("--controller", default="pid+computed-torque",
                   help="controller (see armloop simulate; default pid+computed-torque)")
    p.add_argument("--nonideal", metavar="LIST", default=None,
                   help="plant non-idealities (default: what the model switches on)")
    p.add_argument("--payload-error", type=PAYLOAD_ERROR_KG, default=0.0, metavar="KG",
                   help="simulate this much more payload than the model knows about")
    p.add_argument("--json", action="store_true", help="machine-readable result")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    model = model_from_args(args)
    pose = parse_joint_values(args.pose, model.n, args.deg, "--pose") if args.pose else None
    plant = payload_plant(model, args.payload_error)
    d = diagnose(model, args.joint, move_deg=args.move_deg, hold=args.hold, pose=pose,
                 controller=args.controller, nonideal=args.nonideal, plant_model=plant)
    if args.json:
        print_json({
            "rate_hz": d.rate_hz, "halved_rate_hz": 2 * d.rate_hz, "verdict": d.verdict,
            "worst_joint": d.worst_joint, "improvement_threshold": IMPROVEMENT,
            "explanation": d.explain(),
            "joints": [{
                "joint": jd.joint, "verdict": jd.verdict, "symptom": jd.symptom,
                "ratio": None if math.isnan(jd.ratio) else jd.ratio, "noise_rad": jd.noise,
                "configured": {s: jd.configured.get(s) for s in SYMPTOMS},
                "halved": {s: jd.halved.get(s) for s in SYMPTOMS},
            } for jd in d.joints],
        })
        return 0
    print(f"the same move at {d.rate_hz:g} Hz and at {2 * d.rate_hz:g} Hz (half the period); "
          f"degrees, floor 2 encoder counts")
    head = "".join(f"{s.replace('_', ' '):>26}" for s in SYMPTOMS)
    print(f"  {'joint':<10}{'rate':>7}{head}")
    for jd in d.joints:
        for rate, sym in ((d.rate_hz, jd.configured), (2 * d.rate_hz, jd.halved)):
            vals = "".join(f"{math.degrees(sym.get(s)):>26.4f}" for s in SYMPTOMS)
            print(f"  {jd.joint:<10}{rate:>7g}{vals}")
        what = ("no symptom" if jd.symptom is None else
                f"{jd.symptom.replace('_', ' ')} ×{jd.ratio:.2f} → {jd.verdict}")
        print(f"  {'':<10}{'':>7}  {what}")
    print(f"verdict: {d.verdict.upper()}")
    print(d.explain())
    return 0
