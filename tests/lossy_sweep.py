"""The byte-error sweep of docs/protocol.md ("How much noise"), not a test: run it as

    .venv/bin/python -m tests.lossy_sweep [--rates 0.5,1,2,3,5] [--seeds 3]

Each move of the seed arm (its S-curve 0,0 -> 90,30 deg, its task line, ten waypoints)
and of ``generated_arm(4)`` (2 joints at 1 kHz, a 4-slot queue) streams to a real-time
native board through the fault proxy at each rate (dropped and corrupted, each way);
one JSON line per run, then the passed/total table.
"""

from __future__ import annotations

import argparse

import numpy as np

from armloop.hil.lossy_stream import arm_moves, summary, sweep
from armloop.hil.moves import task_line
from armloop.host.model.arm import load_model
from armloop.host.model.trajectory.planner import plan_move
from tests.support import SEED_ARM, generated_arm


def moves():
    seed = load_model(SEED_ARM)
    gen = generated_arm(4)
    g = arm_moves(gen)
    return [(seed, "scurve", plan_move(seed, np.zeros(2), np.radians([90.0, 30.0]),
                                       "scurve").trajectory),
            (seed, "task-line", task_line(seed)),
            (seed, "waypoints", arm_moves(seed)["waypoints"]),
            *((gen, k, g[k]) for k in ("scurve", "task-line", "waypoints"))]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rates", default="0.5,1,2,3,5")
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    rows = sweep(moves(), [float(x) for x in args.rates.split(",")], args.seeds)
    print(summary(rows))


if __name__ == "__main__":
    main()
