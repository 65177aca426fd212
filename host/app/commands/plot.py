"""``armloop plot``: PNG of a planned move, with joint- and task-space tip paths."""

from __future__ import annotations

import argparse

from armloop.host.app.commands._common import add_output, add_subcommand
from armloop.host.app.commands.plan import add_move_arguments, plan_from_args
from armloop.host.model.errors import PlanningError
from armloop.host.model.kinematics import forward, joint_positions
from armloop.host.model.plotting import plot_trajectory
from armloop.host.model.trajectory.planner import dense_times, plan_move


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "plot",
        help="PNG of a move: q, qd, qdd, jerk per joint and the tip path",
        description="Plan a move and plot position, velocity, acceleration and jerk per joint, "
        "and the tip path in the plane for joint-space and task-space interpolation side by "
        "side.",
        example="armloop plot examples/seed_arm.toml --from 30,45 --to -30,45 --deg "
        "--profile quintic -o move.png",
    )
    add_move_arguments(p)
    add_output(p, "-o", "--output", default="move.png", help="PNG file (default move.png)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    model, move = plan_from_args(args)
    s = move.trajectory.sample(dense_times(move.trajectory, 2e-3))
    paths = {}
    joint_move = move if move.space == "joint" else plan_move(
        model, move.q_from, move.q_to, args.profile, "joint")
    jt = joint_move.trajectory.sample(dense_times(joint_move.trajectory, 2e-3))
    paths["joint-space interpolation"] = forward(model.lengths, jt.q)
    try:
        line = move if move.space == "task" else plan_move(
            model, move.q_from, move.q_to, args.profile, "task")
        lt = line.trajectory.sample(dense_times(line.trajectory, 2e-3))
        paths["task-space straight line"] = forward(model.lengths, lt.q)
    except PlanningError as exc:
        print(f"note: no straight-line path for comparison: {exc}")
    poses = [joint_positions(model.lengths, move.q_from), joint_positions(model.lengths, move.q_to)]
    title = f"{model.name}: {move.profile} ({move.space} space), {move.duration:.4f} s"
    out = plot_trajectory(s, model.joint_names, args.output, title, paths, poses)
    print(f"wrote {out}")
    return 0
