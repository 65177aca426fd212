"""``armloop tune``: the seed's tuning procedure for one joint, on the simulated plant."""

from __future__ import annotations

import argparse
import math

from armloop.host.app.commands._common import (
    PAYLOAD_ERROR_KG,
    Ranged,
    add_model_argument,
    add_output,
    add_subcommand,
    model_from_args,
    parse_joint_values,
    payload_plant,
    print_json,
)
from armloop.host.model.tuning import (
    OVERSHOOT_TARGET,
    STEP_DEG,
    TuneStep,
    tune_joint,
    write_tuned,
)

STEP = Ranged(0, 45, "°", "a small step keeps the loop linear", lo_open=True, hi_open=True)
OVERSHOOT_PCT = Ranged(0, 100, "%", "a share of the step: Kd is raised until the overshoot is "
                       "below it, and no Kd reaches 0 %", lo_open=True, hi_open=True)


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "tune",
        help="tune one joint's PID on the simulated plant, the seed's way",
        description="Lock the other joints, turn on gravity feedforward, hold Ki = Kd = 0 and "
        "raise Kp in geometric steps until a small step response oscillates without "
        "decaying; halve Kp; raise Kd until the overshoot is below the target; add a small "
        "Ki only if a steady-state error remains. Prints every trial and the sampled-loop "
        "critical gain the linear analysis predicts. Writes nothing unless --write is given.",
        example="armloop tune examples/seed_arm.toml --joint shoulder --write tuned.toml",
    )
    add_model_argument(p)
    p.add_argument("--joint", metavar="NAME", required=True, help="the joint to tune")
    add_output(p, "--write", metavar="FILE", help="write the model with the new gains here "
               "(the original text with only this joint's kp/ki/kd replaced); not the input "
               "ARM.toml itself unless --force")
    p.add_argument("--force", action="store_true",
                   help="let --write replace the input ARM.toml")
    p.add_argument("--pose", metavar="Q1,Q2,..", help="pose to tune at (default: all 0)")
    p.add_argument("--deg", action="store_true", help="--pose is in degrees")
    p.add_argument("--step-deg", type=STEP, default=STEP_DEG,
                   help=f"size of the test step in degrees (default {STEP_DEG:g})")
    p.add_argument("--overshoot", type=OVERSHOOT_PCT, default=100 * OVERSHOOT_TARGET,
                   metavar="PCT",
                   help=f"overshoot target for Kd, percent (default {100 * OVERSHOOT_TARGET:g})")
    p.add_argument("--payload-error", type=PAYLOAD_ERROR_KG, default=0.0, metavar="KG",
                   help="simulate this much more payload than the model (and so the gravity "
                   "feedforward) knows about")
    p.add_argument("--nonideal", metavar="LIST", default=None,
                   help="plant non-idealities (default: what the model switches on)")
    p.add_argument("--json", action="store_true", help="machine-readable result")
    p.set_defaults(func=run)


def _show(s: TuneStep) -> None:
    print(f"  [{s.stage}] kp {s.kp:<8g} ki {s.ki:<8g} kd {s.kd:<8g} {s.note}", flush=True)


def run(args: argparse.Namespace) -> int:
    model = model_from_args(args)
    pose = parse_joint_values(args.pose, model.n, args.deg, "--pose") if args.pose else None
    plant = payload_plant(model, args.payload_error)
    if not args.json:
        print(f"tuning joint '{args.joint}' of {model.name} at {model.control.rate_hz:g} Hz "
              f"(other joints locked, gravity feedforward on, {args.step_deg:g}° steps)")
    res = tune_joint(model, args.joint, pose=pose, step_deg=args.step_deg, plant_model=plant,
                     nonideal=args.nonideal, overshoot_target=args.overshoot / 100.0,
                     echo=None if args.json else _show)
    j = model.joint_names.index(res.joint)
    if args.write:
        write_tuned(args.model, j, res, args.write)
    if args.json:
        print_json({
            "joint": res.joint, "kp": res.kp, "ki": res.ki, "kd": res.kd,
            "kp_oscillation": res.kp_oscillation, "kp_last_stable": res.kp_last_stable,
            "oscillation_frequency_rad_s": None if math.isnan(res.oscillation_frequency)
            else res.oscillation_frequency,
            "predicted_critical_kp": res.predicted_critical_kp,
            "predicted_frequency_rad_s": res.predicted_frequency,
            "written": args.write,
            "steps": [{"stage": s.stage, "kp": s.kp, "ki": s.ki, "kd": s.kd, "note": s.note}
                      for s in res.steps],
        })
        return 0
    print(f"sustained oscillation first at Kp = {res.kp_oscillation:g} (last decaying "
          f"{res.kp_last_stable:g}), at {res.oscillation_frequency:.2f} rad/s; the sampled-loop "
          f"analysis predicts Kp = {res.predicted_critical_kp:.4g} at "
          f"{res.predicted_frequency:.2f} rad/s")
    print(f"result for '{res.joint}': kp = {res.kp:g}, ki = {res.ki:g}, kd = {res.kd:g}")
    if args.write:
        print(f"written to {args.write}")
    else:
        print("(nothing written; add --write FILE to save these gains)")
    return 0
