"""``armloop plan``: plan a move and print its duration and per-joint peaks."""

from __future__ import annotations

import argparse
import csv
import io
import math

import numpy as np

from armloop.host.app.commands._common import (
    RATE_HZ,
    add_model_argument,
    add_output,
    add_subcommand,
    model_from_args,
    parse_joint_values,
    print_json,
)
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import write_text_atomic
from armloop.host.model.kinematics import forward
from armloop.host.model.trajectory.pieces import Samples
from armloop.host.model.trajectory.planner import SPACES, PlannedMove, dense_times, plan_move
from armloop.host.model.trajectory.profile import PROFILE_NAMES

PROFILES = PROFILE_NAMES


def add_move_arguments(p: argparse.ArgumentParser) -> None:
    """--from/--to/--deg/--profile/--space, shared by plan and plot."""
    add_model_argument(p)
    p.add_argument("--from", dest="q_from", required=True, metavar="Q1,Q2,...",
                   help="start pose, joint values in joint order (rad unless --deg)")
    p.add_argument("--to", dest="q_to", required=True, metavar="Q1,Q2,...", help="target pose")
    p.add_argument("--deg", action="store_true", help="poses are in degrees")
    p.add_argument("--profile", choices=PROFILES, default="trapezoid",
                   help="velocity profile in joint space (default trapezoid)")
    p.add_argument("--space", choices=SPACES, default="joint",
                   help="joint: interpolate joints; task: straight tip line (default joint)")


def plan_from_args(args: argparse.Namespace) -> tuple[ArmModel, PlannedMove]:
    model = model_from_args(args)
    q0 = parse_joint_values(args.q_from, model.n, args.deg, "--from")
    q1 = parse_joint_values(args.q_to, model.n, args.deg, "--to")
    return model, plan_move(model, q0, q1, profile=args.profile, space=args.space)


def peaks(move: PlannedMove) -> Samples:
    return move.trajectory.sample(dense_times(move.trajectory, 1e-4))


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "plan",
        help="plan a move: duration, per-joint peaks, CSV",
        description="Plan a rest-to-rest move between two poses under the arm's limits and "
        "print its duration and each joint's peak velocity, acceleration and jerk. "
        "Moves outside the position limits are refused before anything is planned.",
        example="armloop plan examples/seed_arm.toml --from 0,0 --to 90,0 --deg "
        "--profile trapezoid --csv move.csv",
    )
    add_move_arguments(p)
    p.add_argument("--rate", type=RATE_HZ, metavar="HZ",
                   help=f"CSV sample rate, {RATE_HZ.describe()} (default: the arm's control "
                   "rate)")
    add_output(p, "--csv", metavar="FILE", help="write the sampled move to FILE")
    p.add_argument("--json", action="store_true", help="machine-readable summary")
    p.set_defaults(func=run)


def summary(model: ArmModel, move: PlannedMove) -> dict:
    s = peaks(move)
    joints = []
    for j, name in enumerate(model.joint_names):
        joints.append({
            "name": name,
            "from": float(move.q_from[j]),
            "to": float(move.q_to[j]),
            "peak_velocity": float(np.max(np.abs(s.qd[:, j]))),
            "peak_acceleration": float(np.max(np.abs(s.qdd[:, j]))),
            "peak_jerk": float(np.max(np.abs(s.qddd[:, j]))),
        })
    return {
        "model": model.name,
        "profile": move.profile,
        "space": move.space,
        "duration": move.duration,
        "pieces": len(move.trajectory.pieces),
        "joints": joints,
    }


def write_csv(model: ArmModel, move: PlannedMove, rate: float, path: str) -> None:
    """Sampled move as CSV: t (s), <joint>.q/.qd/.qdd/.qddd (rad...), tip.x, tip.y (m)."""
    if not (rate > 0 and math.isfinite(rate)):
        raise ArmloopError(f"--rate: must be a positive number of Hz, got {rate}")
    n = int(math.floor(move.duration * rate + 1e-9)) + 1
    t = np.arange(n) / rate
    if t[-1] < move.duration:
        t = np.append(t, move.duration)
    s = move.trajectory.sample(t)
    tip = forward(model.lengths, s.q)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    header = ["t"]
    for name in model.joint_names:
        header += [f"{name}.q", f"{name}.qd", f"{name}.qdd", f"{name}.qddd"]
    w.writerow(header + ["tip.x", "tip.y"])
    for i in range(t.size):
        row = [f"{t[i]:.9g}"]
        for j in range(model.n):
            row += [f"{s.q[i, j]:.12g}", f"{s.qd[i, j]:.12g}", f"{s.qdd[i, j]:.12g}",
                    f"{s.qddd[i, j]:.12g}"]
        w.writerow(row + [f"{tip[i, 0]:.12g}", f"{tip[i, 1]:.12g}"])
    write_text_atomic(path, buf.getvalue())


def run(args: argparse.Namespace) -> int:
    model, move = plan_from_args(args)
    info = summary(model, move)
    if args.csv:
        rate = model.control.rate_hz if args.rate is None else args.rate
        write_csv(model, move, rate, args.csv)
    if args.json:
        print_json(info)
        return 0
    where = "straight tip line" if move.space == "task" else f"{move.profile} in joint space"
    print(f"{model.name}: {where}, {info['pieces']} polynomial pieces")
    print(f"duration {move.duration:.4f} s")
    print(f"{'joint':<12}{'from (°)':>10}{'to (°)':>10}{'peak v (rad/s)':>16}"
          f"{'peak a (rad/s²)':>17}{'peak j (rad/s³)':>17}")
    for j in info["joints"]:
        print(f"{j['name']:<12}{math.degrees(j['from']):>10.3f}{math.degrees(j['to']):>10.3f}"
              f"{j['peak_velocity']:>16.4f}{j['peak_acceleration']:>17.4f}{j['peak_jerk']:>17.4f}")
    if args.csv:
        print(f"wrote {args.csv}")
    return 0
