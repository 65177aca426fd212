"""``armloop sim``: run a move in closed loop on the simulated arm and print its metrics."""

from __future__ import annotations

import argparse
import math

import numpy as np

from armloop.host.app.commands._common import (
    RATE_HZ,
    Ranged,
    add_model_argument,
    add_output,
    add_subcommand,
    model_from_args,
    parse_joint_values,
    print_json,
)
from armloop.host.model.closed_loop import (
    CONTROLLERS,
    LOG_MEMORY_BUDGET,
    SimResult,
    headline_duration,
    headline_poses,
    headline_table,
    log_bytes,
    max_duration,
    memory_text,
    plant_steps,
    simulate,
)
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plant import NONIDEALITIES, ArmPlant, parse_nonideal
from armloop.host.model.plotting import pyplot, save_atomic
from armloop.host.model.trajectory.profile import PROFILE_NAMES
from armloop.host.model.trajectory.sync import plan_for_model

PROFILES = (*PROFILE_NAMES, "step")
DURATION_S = Ranged(0, None, "s", lo_open=True)
DELAY_S = Ranged(0, 1, "s", "the computation delay: at most one control period, checked "
                 "against the rate")
STEP_S = Ranged(1e-6, 1, "s", "the plant's integration step: finer than 1 µs only costs time "
                "and memory; at most one control period, checked against the rate")


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "sim",
        help="simulate a move in closed loop on the arm with its non-idealities",
        description="Plan a move, run it through the controller sampled at the arm's control "
        "rate with its computation delay, on the simulated arm with the chosen "
        "non-idealities (" + ", ".join(NONIDEALITIES) + "), and print each joint's peak "
        "tracking error, overshoot, settling time (one encoder count), steady-state error, "
        "peak torque and residual vibration. Angles are printed in degrees. --headline "
        "runs the seed's 90° shoulder move as a step and as the full stack, then with "
        "each non-ideality in turn.",
        example="armloop sim examples/seed_arm.toml --move 0,0:90,0 --deg --profile trapezoid "
        "--controller pid+computed-torque --nonideal coulomb,quantization --plot sim.png",
    )
    add_model_argument(p)
    p.add_argument("--move", metavar="Q1,..:Q1,..", help="start:target pose (rad unless --deg)")
    p.add_argument("--deg", action="store_true", help="poses are in degrees")
    p.add_argument("--profile", choices=PROFILES, default="trapezoid",
                   help="reference profile; step = write the target straight in "
                   "(default trapezoid)")
    p.add_argument("--controller", choices=CONTROLLERS, default="pid+computed-torque",
                   help="controller (default pid+computed-torque)")
    p.add_argument("--nonideal", metavar="LIST",
                   help="comma-separated non-idealities, 'all' or 'none' (default: those the "
                   "arm file switches on)")
    p.add_argument("--duration", type=DURATION_S, metavar="S",
                   help="simulated time (default: the move plus 1 s); every plant step is "
                   f"kept, so at most {memory_text(LOG_MEMORY_BUDGET)} of them (about 300 s "
                   "of the seed arm at its 0.1 ms step)")
    p.add_argument("--rate", type=RATE_HZ, metavar="HZ",
                   help=f"control rate, {RATE_HZ.describe()} (default the arm's)")
    p.add_argument("--delay", type=DELAY_S, metavar="S",
                   help="computation delay, at most one control period (default the arm's)")
    p.add_argument("--step", type=STEP_S, metavar="S",
                   help="plant internal step, at most one control period (default the arm's "
                   "plant.step)")
    p.add_argument("--form", choices=("full", "simplified"), default="full",
                   help="plant dynamics: the coupled chain or the seed's per-joint "
                   "J·q̈ = τ − b·q̇ − g(q) (default full)")
    p.add_argument("--feedforward-form", choices=("full", "simplified"), default="full",
                   help="model the computed-torque feedforward uses (default full)")
    add_output(p, "--csv", metavar="FILE", help="write the fine-step log to FILE")
    add_output(p, "--plot", metavar="FILE.png", help="plot position, error and torque")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--headline", action="store_true",
                   help="the seed's headline comparison instead of --move")
    p.set_defaults(func=run)


def _parse_move(text: str, n: int, deg: bool) -> tuple[np.ndarray, np.ndarray]:
    parts = text.split(":")
    if len(parts) != 2:
        raise ArmloopError(f"--move: expected START:TARGET (e.g. 0,0:90,0), got {text!r}")
    return (parse_joint_values(parts[0], n, deg, "--move start"),
            parse_joint_values(parts[1], n, deg, "--move target"))


def _reference(model, q0, q1, profile):
    if profile == "step":
        model.check_within_limits(q0, "start pose")
        model.check_within_limits(q1, "target pose")
        return q1, 0.0

    traj = plan_for_model(model, q0, q1, profile).to_pieces()
    return traj, traj.duration


def check_sizes(model, args: argparse.Namespace, duration: float, rate: float | None) -> None:
    """Refuse a --delay or --step longer than the control period, and a run that would keep
    more plant steps than memory allows, naming the option to change."""
    rate = model.control.rate_hz if rate is None else rate
    dt = 1.0 / rate
    period = f"one control period ({dt * 1e3:g} ms at {rate:g} Hz)"
    if args.delay is not None and args.delay > dt:
        raise ArmloopError(f"--delay {args.delay:g}: at most {period}: the computation delay "
                           "is part of one control tick")
    if args.step is not None and args.step > dt:
        raise ArmloopError(f"--step {args.step:g}: at most {period}: the plant takes whole "
                           "steps per control tick")
    h = model.plant.step if args.step is None else args.step
    need = log_bytes(model.n, plant_steps(duration, dt, h))
    if need <= LOG_MEMORY_BUDGET:
        return
    why = (f"the simulation keeps every {h * 1e3:g} ms plant step of {model.n} joints in "
           f"memory: {duration:g} s would need {memory_text(need)}, over the "
           f"{memory_text(LOG_MEMORY_BUDGET)} it allows")
    longest = f"{max_duration(model.n, dt, h):.4g} s"
    if args.duration is not None:
        raise ArmloopError(f"--duration {args.duration:g}: at most {longest} here ({why})")
    if args.step is not None:
        raise ArmloopError(f"--step {args.step:g}: too fine for a {duration:g} s run ({why}); "
                           "give a coarser --step or a shorter --duration")
    raise ArmloopError(f"the move plus 1 s is {duration:g} s, too long to simulate ({why}); "
                       f"give a --duration of at most {longest}")


def run(args: argparse.Namespace) -> int:
    model = model_from_args(args)
    if args.headline:
        check_sizes(model, args, headline_duration(model) if args.duration is None
                    else args.duration, None)
        return _headline(model, args)
    if not args.move:
        raise ArmloopError("--move START:TARGET is required (or use --headline)")
    q0, q1 = _parse_move(args.move, model.n, args.deg)
    enabled = parse_nonideal(args.nonideal, model)
    ref, ref_end = _reference(model, q0, q1, args.profile)
    duration = args.duration if args.duration is not None else ref_end + 1.0
    check_sizes(model, args, duration, args.rate)
    result = simulate(model, ref, duration, args.controller, enabled, rate_hz=args.rate,
                      delay=args.delay, q0=q0, form=args.form,
                      controller_form=args.feedforward_form, step=args.step)
    if args.csv:
        result.to_csv(args.csv)
    if args.plot:
        plot(result, args.plot)
    if args.json:
        print_json({"model": model.name, "controller": args.controller,
                    "profile": args.profile, "nonideal": sorted(enabled),
                    "duration": duration, "reference_end": ref_end,
                    "metrics": result.metrics_dict()})
        return 0
    plant = ArmPlant(model, enabled, form=args.form, step=args.step, q0=q0)
    control = result.model.control
    delay = control.computation_delay if args.delay is None else args.delay
    print(f"{model.name}: {args.profile} move, {args.controller}, "
          f"{control.rate_hz:g} Hz, delay {delay * 1e3:g} ms, {args.form} dynamics")
    print(f"non-idealities: {', '.join(sorted(enabled)) or 'none'}")
    res = plant.resonance_hz()
    if np.any(np.isfinite(res)):
        print("joint resonance: " + ", ".join(
            f"{nm} {f:.1f} Hz" for nm, f in zip(model.joint_names, res, strict=True)
            if math.isfinite(f)))
    print_metrics_table(result)
    return 0


def _fmt_time(t: float) -> str:
    return "   never" if math.isinf(t) else f"{t:8.3f}"


def print_metrics_table(result: SimResult) -> None:
    print(f"{'joint':<10} {'peak err°':>10} {'overshoot°':>11} {'settle s':>8} "
          f"{'final err°':>11} {'peak N·m':>9} {'resid p-p°':>11}")
    for name, m in zip(result.model.joint_names, result.metrics(), strict=True):
        print(f"{name:<10} {math.degrees(m.peak_error):10.4f} {math.degrees(m.overshoot):11.4f} "
              f"{_fmt_time(m.settling_time)} {math.degrees(m.steady_state_error):11.4f} "
              f"{m.peak_torque:9.3f} {math.degrees(m.residual_vibration):11.4f}")
    print("settling band: one encoder count "
          f"({', '.join(f'{math.degrees(b):.4f}°' for b in result.band)})")


def _headline(model, args) -> int:
    rows = headline_table(model, duration=args.duration, step=args.step)
    if args.json:
        print_json([{"label": r.label, "reference": r.reference, "nonideal": list(r.nonideal),
                     "metrics": {nm: {k: (None if isinstance(v, float) and math.isinf(v) else v)
                                      for k, v in m.__dict__.items()}
                                 for nm, m in zip(model.joint_names, r.metrics, strict=True)}}
                    for r in rows])
        return 0
    name = model.joint_names[0]
    q0, q1 = headline_poses(model)
    print(f"{model.name}: {name} {math.degrees(q0[0]):g}° → {math.degrees(q1[0]):g}° (60 % of "
          "the way to its farther limit; the seed arm's 90°), pid+computed-torque; plant with "
          "viscous + Coulomb friction and encoder quantisation")
    print(f"{'run':<28} {'peak err°':>10} {'overshoot°':>11} {'settle s':>8} "
          f"{'final err°':>11} {'peak N·m':>9} {'resid p-p°':>11}")
    for r in rows:
        m = r.metrics[0]
        print(f"{r.label:<28} {math.degrees(m.peak_error):10.4f} "
              f"{math.degrees(m.overshoot):11.4f} {_fmt_time(m.settling_time)} "
              f"{math.degrees(m.steady_state_error):11.4f} {m.peak_torque:9.3f} "
              f"{math.degrees(m.residual_vibration):11.4f}")
    for note in rows.notes:
        print(note)
    print(f"one encoder count = {math.degrees(model.joints[0].encoder.resolution):.4f}°")
    return 0


def plot(result: SimResult, path: str) -> None:
    """PNG: position vs desired, tracking error and applied torque, per joint (degrees)."""

    plt = pyplot()

    n = result.model.n
    fig, axes = plt.subplots(3, n, figsize=(5 * n, 8), sharex=True, squeeze=False)
    for i, name in enumerate(result.model.joint_names):
        ax = axes[0, i]
        ax.plot(result.t, np.degrees(result.q_des[:, i]), "--", label="desired")
        ax.plot(result.t, np.degrees(result.q[:, i]), label="actual")
        ax.set_title(name)
        ax.set_ylabel("position (°)")
        ax.legend(loc="best")
        axes[1, i].plot(result.t, np.degrees(result.q_des[:, i] - result.q[:, i]))
        axes[1, i].set_ylabel("tracking error (°)")
        axes[2, i].plot(result.t, result.tau[:, i])
        axes[2, i].set_ylabel("torque (N·m)")
        axes[2, i].set_xlabel("t (s)")
    fig.suptitle(f"{result.model.name}: {result.controller}; "
                 f"{', '.join(sorted(result.enabled)) or 'ideal plant'}")
    fig.tight_layout()
    try:
        save_atomic(fig, path, dpi=100)
    except OSError as exc:
        raise ArmloopError(f"cannot write {path}: {exc.strerror}") from None
