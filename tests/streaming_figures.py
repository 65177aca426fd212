"""The queue-depth and shortest-piece tables of docs/firmware.md, not a test: run it as

    .venv/bin/python -m tests.streaming_figures [--moves]

The first table: per arm and board, the slots (the most the firmware's measured RAM
leaves room for), the firmware's static RAM with them against the board's budget, the
shortest piece and the refill time of a piece twice that long. With ``--moves``, the
second: how much each streamed move of the 3-joint Uno arms is re-timed (``stretch``)
to pieces the queue can take: the S-curve, trapezoid and quintic 0 -> (1.5, -1.0, 0.8)
rad, and the moves ``tests/test_streaming.py`` streams (ten S-curve waypoints, a planned
CSV refitted, a task-space line).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from armloop.codegen import streaming as S
from armloop.codegen.arm_generator import with_board_pins
from armloop.codegen.firmware_build import PinConflict
from armloop.host.app.commands.plan import write_csv
from armloop.host.app.commands.stream import load_waypoints, refit_planned
from armloop.host.model.arm import ArmModel, load_model
from armloop.host.model.errors import ArmloopError, PlanningError
from armloop.host.model.trajectory.planner import plan_move
from armloop.host.model.trajectory.waypoints import plan_waypoints_for_model
from tests.support import SEED_ARM, SIX_ARM, generated_arm, on_uno_pins, six_arm_first_joints

#: (label, model) per row; each on the boards its pins wire to (or rewired for them).
ARMS = [
    ("seed_arm", lambda: load_model(SEED_ARM)),
    ("six_joint_arm", lambda: load_model(SIX_ARM)),
    ("six_joint_arm, first 3 joints", lambda: six_arm_first_joints(3)),
    ("generated_arm(13, 3)", lambda: generated_arm(13, 3)),
    ("generated_arm(2, 3)", lambda: generated_arm(2, 3)),
    ("generated_arm(10, 3)", lambda: generated_arm(10, 3)),
    ("generated_arm(5, 1)", lambda: generated_arm(5, 1)),
    ("generated_arm(3, 4)", lambda: generated_arm(3, 4)),
]


def _on(model: ArmModel, board: str) -> ArmModel | None:
    try:
        S.streaming_figures(model, board)
        return model
    except PinConflict:
        try:
            return with_board_pins(model, board)
        except ArmloopError:
            return None


def figures_table() -> str:
    rows = ["| arm | joints | rate | board | slots | static RAM / budget (bytes) | "
            "min piece (ticks / ms) | refill of a piece of 2·L (ms) |",
            "|---|---|---|---|---|---|---|---|"]
    for label, make in ARMS:
        base = make()
        for board in ("uno", "mega"):
            model = _on(base, board)
            if model is None:
                rows.append(f"| {label} | {base.n} | {base.control.rate_hz:g} Hz | {board} | "
                            "– | the pins do not wire to it | – | – |")
                continue
            f = S.streaming_figures(model, board)
            ram = f"{f.firmware_ram} / {f.ram_budget}"
            if f.min_piece_ticks is None:
                piece, refill = f"none: {f.problem}", "–"
            else:
                piece = f"{f.min_piece_ticks} / {f.min_piece_ms:.0f}"
                rt = S.refill_time(model.n, model.control.rate_hz)
                refill = f"{rt.total(2 * f.min_piece_ticks) * 1e3:.1f}"
            if f.firmware_ram > f.ram_budget:
                ram += " (over: the build refuses it)"
            rows.append(f"| {label} | {model.n} | {model.control.rate_hz:g} Hz | {board} | "
                        f"{f.queue_depth} | {ram} | {piece} | {refill} |")
    return "\n".join(rows)


def uno_moves(model: ArmModel) -> dict[str, object]:
    """The moves of ``tests/test_streaming.py``'s 3-joint Uno streams, planned."""
    lo = np.array([j.limits.q_min for j in model.joints])
    hi = np.array([j.limits.q_max for j in model.joints])
    rng = np.random.default_rng(12)
    poses = np.vstack([np.zeros(3), lo * 0.1 + (hi - lo) * 0.8 * rng.random((9, 3))])
    poses = np.clip(poses, lo * 0.9, hi * 0.9)
    target = np.clip(np.array([0.6, -0.5, 0.4]), lo * 0.9, hi * 0.9)
    out: dict[str, object] = {}
    with tempfile.TemporaryDirectory() as tmp:
        wp = Path(tmp) / "poses.toml"
        wp.write_text("poses = [" + ", ".join("[" + ", ".join(f"{x:.6f}" for x in q) + "]"
                                             for q in poses) + "]\n")
        out["10 waypoints"] = plan_waypoints_for_model(model, load_waypoints(wp, model)[0],
                                                       profile="scurve").trajectory
        csv = Path(tmp) / "move.csv"
        write_csv(model, plan_move(model, np.zeros(3), target, profile="scurve"),
                  model.control.rate_hz, str(csv))
        out["planned CSV"] = refit_planned(csv, model)
    out["task line"] = "not planned: out of reach within the limits"
    for goal in (target, np.clip(np.array([0.5, -0.5, 0.3]), lo * 0.9, hi * 0.9)):
        try:
            out["task line"] = plan_move(model, np.zeros(3), goal, space="task").trajectory
            break
        except PlanningError:
            continue
    return out


def moves_table() -> str:
    rows = ["| arm (Uno) | move | pieces planned | pieces streamed (shortest ticks) | "
            "re-timed by |", "|---|---|---|---|---|"]
    six3 = on_uno_pins(six_arm_first_joints(3))
    arms = [("six_joint_arm, first 3", six3), ("generated_arm(13, 3)",
                                                on_uno_pins(generated_arm(13, 3)))]
    for label, model in arms:
        moves: dict[str, object] = {}
        if model is six3:
            for prof in ("scurve", "trapezoid", "quintic"):
                moves[f"{prof} to (1.5, -1.0, 0.8)"] = plan_move(
                    model, np.zeros(3), np.array([1.5, -1.0, 0.8]), profile=prof).trajectory
        moves.update(uno_moves(model))
        for name, pp in moves.items():
            if isinstance(pp, str):
                rows.append(f"| {label} | {name} | {pp} | – | – |")
                continue
            try:
                pieces, merged = S.board_pieces(model, pp, board="uno")
            except ArmloopError as exc:
                rows.append(f"| {label} | {name} | {len(pp.pieces)} | refused: {exc} | – |")
                continue
            rows.append(f"| {label} | {name} | {len(pp.pieces)} | {len(pieces)} "
                        f"({min(p.ticks for p in pieces)}) | {merged.stretch:.2f} |")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moves", action="store_true", help="also the re-timing of the moves")
    args = ap.parse_args()
    print(figures_table())
    if args.moves:
        print()
        print(moves_table())


if __name__ == "__main__":
    main()
