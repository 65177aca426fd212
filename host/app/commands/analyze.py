"""``armloop analyze``: per-joint loop margins and what each control rate costs."""

from __future__ import annotations

import argparse
import math
from typing import Any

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
from armloop.host.model.analysis import DEFAULT_RATES, JointAnalysis, analyze, bode_plot
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError

DELAY_FRACTION = Ranged(0, 1, "control period", "the computation delay is part of one "
                        "control tick")


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "analyze",
        help="loop margins per joint, continuous and sampled, at several control rates",
        description="Linearise each joint at a pose and print its crossover, phase and gain "
        "margins and the predicted damping, then a table over control rates: the phase "
        "margin by the 1.5-period delay rule beside the exact sampled-data loop (zero-order "
        "hold, the model's computation delay, the firmware's discrete PID). Warns below "
        "45° of phase margin. Equations: docs/analysis.md.",
        example="armloop analyze examples/seed_arm.toml --pose 0,45 --deg --rates 50,200,1000 "
        "--bode loop.png",
    )
    add_model_argument(p)
    p.add_argument("--pose", metavar="Q1,Q2,..", help="linearisation pose (default: all 0)")
    p.add_argument("--deg", action="store_true", help="--pose is in degrees")
    p.add_argument("--rates", metavar="HZ,..", default=None,
                   help="control rates to tabulate (default: 50,100,200,500,1000 and the "
                   "model's own)")
    p.add_argument("--joint", metavar="NAME", action="append",
                   help="analyse only this joint (repeatable)")
    p.add_argument("--form", choices=("full", "simplified"), default="full",
                   help="J = M_ii(q) of the whole arm (full) or the drive inertia alone "
                   "(simplified, the seed's single-joint model)")
    p.add_argument("--no-gravity-stiffness", dest="gravity_stiffness", action="store_false",
                   help="leave out ∂g/∂q (kept by default: the gravity feedforward uses the "
                   "desired pose, so it does not cancel it)")
    p.add_argument("--delay-fraction", type=DELAY_FRACTION, default=None, metavar="D",
                   help="computation delay in control periods, 0..1 (default: the model's "
                   "computation_delay / dt)")
    add_output(p, "--bode", metavar="FILE.png", help="write a Bode plot of the loop gains")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--strict", action="store_true", help="exit 1 if there is any warning")
    p.set_defaults(func=run)


def parse_rates(text: str | None, model: ArmModel) -> list[float]:
    """``"50,100"`` → [50.0, 100.0]; None → the defaults plus the model's own rate."""
    if text is None:
        rates = set(DEFAULT_RATES) | {model.control.rate_hz}
        return sorted(rates)
    out = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            r = float(part)
        except ValueError:
            raise ArmloopError(f"--rates: not a number: {part!r}") from None
        out.append(RATE_HZ.check(r, "--rates"))
    if not out:
        raise ArmloopError("--rates: give at least one rate in Hz")
    return out


def joint_indices(model: ArmModel, names: list[str] | None) -> list[int] | None:
    if not names:
        return None
    idx = []
    for nm in names:
        if nm not in model.joint_names:
            raise ArmloopError(f"--joint: no joint named {nm!r} (joints: "
                               f"{', '.join(model.joint_names)})")
        idx.append(model.joint_names.index(nm))
    return idx


def run(args: argparse.Namespace) -> int:
    model = model_from_args(args)
    q = parse_joint_values(args.pose, model.n, args.deg, "--pose") if args.pose else None
    rates = parse_rates(args.rates, model)
    results = analyze(model, q, rates, args.form, args.gravity_stiffness, args.delay_fraction,
                      joint_indices(model, args.joint))
    warnings = [w for ja in results for w in ja.warnings]
    if args.bode:
        bode_plot(results, args.bode)
    if args.json:
        print_json({"model": model.name, "model_hash": model.model_hash(),
                    "configured_rate_hz": model.control.rate_hz,
                    "joints": [as_dict(ja) for ja in results], "warnings": warnings,
                    "bode": args.bode})
    else:
        print_text(model, results)
        for w in warnings:
            print(f"warning: {w}")
        if args.bode:
            print(f"Bode plot written to {args.bode}")
    return 1 if (args.strict and warnings) else 0


def as_dict(ja: JointAnalysis) -> dict[str, Any]:
    p, g = ja.plant, ja.gains
    return {
        "joint": ja.joint, "pose_rad": list(ja.pose), "form": ja.form,
        "inertia": p.inertia, "viscous": p.viscous, "stiffness": p.stiffness,
        "kp": g.kp, "ki": g.ki, "kd": g.kd, "derivative_cutoff_hz": g.derivative_cutoff_hz,
        "damping_ratio": ja.zeta if math.isfinite(ja.zeta) else None,
        "predicted_overshoot": ja.overshoot,
        "natural_frequency_rad_s": ja.natural_frequency,
        "continuous": ja.continuous.as_dict(), "continuous_stable": ja.continuous_stable,
        "rates": [
            {"rate_hz": r.rate_hz, "dt": r.dt, "delay_fraction": r.delay_fraction,
             "rule_delay_s": 1.5 * r.dt, "rule_lag_at_crossover_deg": r.rule_lag_at_crossover,
             "rule": r.rule.as_dict(), "discrete": r.discrete.as_dict(),
             "discrete_stable": r.discrete_stable, "warning": r.warning}
            for r in ja.rows
        ],
        "warnings": ja.warnings,
    }


def _fmt(x: float, spec: str, width: int) -> str:
    if math.isnan(x):
        return "—".rjust(width)
    if math.isinf(x):
        return "∞".rjust(width)
    return format(x, spec).rjust(width)


def print_text(model: ArmModel, results: list[JointAnalysis]) -> None:
    for ja in results:
        p, g = ja.plant, ja.gains
        pose = ", ".join(f"{math.degrees(x):.2f}°" for x in ja.pose)
        print(f"joint '{ja.joint}' at ({pose}): J = {p.inertia:.5g} kg·m² ({ja.form}), "
              f"b = {p.viscous:.4g} N·m·s/rad, k = {p.stiffness:.4g} N·m/rad")
        print(f"  gains kp {g.kp:g}  ki {g.ki:g}  kd {g.kd:g}"
              + (f"  derivative low-pass {g.derivative_cutoff_hz:g} Hz"
                 if g.derivative_cutoff_hz else ""))
        print(f"  ζ = (kd + b)/(2√(kp·J)) = {ja.zeta:.3f}, predicted overshoot "
              f"{100 * ja.overshoot:.2f} %, ωn = {ja.natural_frequency:.2f} rad/s")
        c = ja.continuous
        print(f"  continuous, no delay: crossover {_fmt(c.crossover, '.2f', 0)} rad/s, "
              f"phase margin {_fmt(c.phase_margin, '.1f', 0)}°, gain margin "
              f"{_fmt(c.gain_margin, '.2f', 0)}"
              + ("" if ja.continuous_stable else "  (UNSTABLE)"))
        if ja.rows:
            d = ja.rows[0].delay_fraction
            print(f"  computation delay {d:.2f} control period (held at every rate); "
                  f"1.5T rule = ZOH ½T + one period")
            print("     rate    T ms  1.5T ms  lag@ωc°  PM rule°  GM rule  "
                  "PM sampled°  GM sampled  ωc sampled")
            for r in ja.rows:
                mark = "  <45°" if r.warning else ""
                print(f"  {r.rate_hz:7g} {r.dt * 1e3:7.2f} {1.5 * r.dt * 1e3:8.2f} "
                      f"{_fmt(r.rule_lag_at_crossover, '.2f', 8)} "
                      f"{_fmt(r.rule.phase_margin, '.1f', 9)} {_fmt(r.rule.gain_margin, '.2f', 8)} "
                      f"{_fmt(r.discrete.phase_margin, '.1f', 12)} "
                      f"{_fmt(r.discrete.gain_margin, '.2f', 11)} "
                      f"{_fmt(r.discrete.crossover, '.2f', 11)}"
                      + ("" if r.discrete_stable else "  UNSTABLE") + mark)
        print()
