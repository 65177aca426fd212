"""Streams through a noisy cable: the native board behind the fault proxy, measured.

:func:`stream_run` streams one move to a real-time ``board_native`` (the firmware's link
layer, queue and piece evaluation on a pty), either directly or through a
:class:`~armloop.host.link.faults.FaultProxy` with the given per-byte faults in both
directions, and returns what happened (:class:`StreamRun`): the host's error if any,
the setpoints the board executed (from its tick record), the link's counters and the
proxy's. :func:`arm_moves` derives the moves from the arm's limits (an S-curve, a
straight tip line after a joint-space approach, ten waypoints), so any arm can be run.

``python -m armloop.hil.lossy_stream ARM.toml --rates 0.5,1,2 --seeds 3`` sweeps byte
error rates (each rate both dropped and corrupted, each way) and prints passed/total per
move, retransmissions per run and the CREDITS bytes per second.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.pieces_fixed import evaluate_ticks
from armloop.hil.targets import native_board
from armloop.host.link.errors import LinkError
from armloop.host.link.faults import FaultProxy, Faults
from armloop.host.link.messages import Credits, FaultCode, State, wire_size
from armloop.host.link.session import BoardLink
from armloop.host.link.streamer import fixed_pieces, stream_move
from armloop.host.model.arm import ArmModel, load_model
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.pieces import PiecewisePolynomial
from armloop.host.model.trajectory.planner import plan_move
from armloop.host.model.trajectory.sync import plan_for_model
from armloop.host.model.trajectory.waypoints import plan_waypoints_for_model

#: The moves :func:`arm_moves` makes.
MOVES = ("scurve", "task-line", "waypoints")


def _toward(model: ArmModel, fraction: np.ndarray) -> np.ndarray:
    """Per joint, ``fraction`` of the way from 0 to its upper limit (>0) or its lower
    limit (<0), rad."""
    return np.where(fraction >= 0, fraction * model.q_max, -fraction * model.q_min)


def arm_moves(model: ArmModel) -> dict[str, PiecewisePolynomial]:
    """Three moves from rest at 0 within the arm's limits: ``scurve`` to 60 % of the way to
    the upper limits (the lower ones on odd joints), ``task-line`` (arms of 2+ joints) a
    joint-space approach to a bent pose, then the straight tip line across to the mirror
    pose of the first joint, and ``waypoints`` ten poses at 2-8 % of the limits, no
    dwell. A move the planner cannot make for this arm is left out."""
    n = model.n
    sign = np.array([1.0 if j % 2 == 0 else -1.0 for j in range(n)])
    out: dict[str, PiecewisePolynomial] = {}
    zero = np.zeros(n)
    out["scurve"] = plan_move(model, zero, _toward(model, 0.6 * sign), "scurve").trajectory
    if n >= 2:
        b = _toward(model, np.r_[0.3, np.full(n - 1, 0.5)])
        c = b.copy()
        c[0] = _toward(model, np.r_[-0.3, np.zeros(n - 1)])[0]
        try:
            approach = plan_for_model(model, zero, b, "trapezoid").to_pieces()
            line = plan_move(model, b, c, space="task").trajectory
            out["task-line"] = PiecewisePolynomial.concatenate([approach, line])
        except ArmloopError:
            pass
    rng = np.random.default_rng(n)
    frac = rng.uniform(0.02, 0.08, (10, n)) * np.where(rng.random((10, n)) < 0.5, -1, 1)
    poses = np.vstack([zero, [_toward(model, f) for f in frac]])
    out["waypoints"] = plan_waypoints_for_model(model, poses).trajectory
    return out


@dataclass
class StreamRun:
    """One stream: ``error`` (None: exit 0, the board back in HOLD), ``setpoints`` the
    board executed (counts Q8, RUN ticks and the final one), the link's ``stats``, the
    proxy's byte ``faults`` per direction, and the board's last ``state`` and ``fault``."""

    error: str | None
    setpoints: np.ndarray | None
    reference: np.ndarray
    stats: dict[str, Any]
    faults: dict[str, dict[str, int]] = field(default_factory=dict)
    seconds: float = 0.0
    state: int | None = None
    fault: int | None = None
    held_still: bool | None = None
    torque: np.ndarray | None = None  # the last tick's commanded torque (torque Q)

    @property
    def ok(self) -> bool:
        return self.error is None

    @property
    def exact(self) -> bool:
        """The executed setpoints equal the pieces' integer reference (0 LSB)."""
        return self.setpoints is not None and np.array_equal(self.setpoints, self.reference)

    def credits_bytes_per_s(self) -> float:
        """Board→host bytes/s of the CREDITS frames the host received during the run."""
        return self.stats.get("credit_reports", 0) * wire_size(Credits(0, 0)) / max(
            self.seconds, 1e-9)


def _executed(record: Path, n: int) -> dict[str, Any]:
    """The RUN ticks' setpoints (and the final one), the last state, fault and torque, and
    whether the last 20 ticks held one setpoint."""
    rec = native_board.read_record(record, n)
    if not rec.size:
        return {}
    tail = rec["q_des"][-20:]
    out = {"state": int(rec["state"][-1]), "fault": int(rec["fault"][-1]),
           "held_still": bool(np.all(tail == tail[-1])), "torque": rec["torque"][-1].copy()}
    run = np.flatnonzero(rec["state"] == State.RUN)
    if run.size and np.all(np.diff(run) == 1):
        out["setpoints"] = rec["q_des"][run[0]:run[-1] + 2].astype(np.int64)
    return out


def stream_run(model: ArmModel, trajectory: PiecewisePolynomial, faults: Faults | None = None,
               seed: int = 1, timeout: float = 60.0, worse: Faults | None = None,
               worse_after_start_s: float = 0.0) -> StreamRun:
    """Stream ``trajectory`` to a fresh real-time native board of ``model``, through a
    fault proxy with ``faults`` both ways (fixed ``seed``) or directly (None); ``worse``
    faults take over ``worse_after_start_s`` after the START went through."""
    pieces = fixed_pieces(model, trajectory)
    reference = (evaluate_ticks(pieces) >> 32).astype(np.int64)
    with tempfile.TemporaryDirectory() as tmp:
        record = Path(tmp) / "ticks.bin"
        error, stats, counts = None, {}, {}
        t0 = time.monotonic()
        with native_board.NativeBoard(model, record=record) as board:
            proxy = (FaultProxy(board.port, to_board=faults, to_host=faults, seed=seed,
                                worse=worse, worse_after_start_s=worse_after_start_s).start()
                     if faults is not None else None)
            try:
                port = proxy.port if proxy is not None else board.port
                link = None
                try:
                    link = BoardLink.open(port, model, model.name, handshake_timeout=20.0)
                    link.prepare(timeout=5.0)
                    t0 = time.monotonic()
                    stats = stream_move(link, pieces, timeout=timeout).stats
                except (LinkError, ArmloopError) as exc:
                    error = f"{type(exc).__name__}: {exc}"
                    if link is not None:
                        stats = link.stats.as_dict(link.decoder)
                finally:
                    if link is not None:
                        link.close()
                seconds = time.monotonic() - t0
                if error is not None:
                    time.sleep(1.0)  # the board's own stop and hold, to see in the record
            finally:
                if proxy is not None:
                    counts = {d: dict(c.__dict__) for d, c in proxy.counts.items()}
                    proxy.close()
        ex = _executed(record, model.n)
    return StreamRun(error, ex.get("setpoints"), reference, stats, counts, seconds,
                     ex.get("state"), ex.get("fault"), ex.get("held_still"), ex.get("torque"))


# ----------------------------------------------------------------------------- the sweep


def sweep(cases: list[tuple[ArmModel, str, PiecewisePolynomial]], rates: list[float],
          seeds: int, out=sys.stdout) -> list[dict[str, Any]]:
    """Each (arm, move name, trajectory) at each byte error rate in % (dropped and
    corrupted, both ways), ``seeds`` runs each; one JSON line per run on ``out``; the
    rows."""
    rows = []
    for model, name, trajectory in cases:
        for rate in rates:
            for seed in range(1, seeds + 1):
                f = Faults(drop=rate / 100, corrupt=rate / 100) if rate else None
                r = stream_run(model, trajectory, f, seed)
                row = {"arm": model.name, "move": name, "rate_percent": rate, "seed": seed,
                       "ok": r.ok, "exact": r.exact, "error": r.error,
                       "retransmissions": r.stats.get("retransmissions"),
                       "copies_sent": r.stats.get("copies_sent"),
                       "report_retransmits": r.stats.get("report_retransmits"),
                       "timeouts": r.stats.get("timeouts"),
                       "credits_bytes_per_s": round(r.credits_bytes_per_s(), 1),
                       "seconds": round(r.seconds, 2),
                       "board_state": None if r.state is None else State(r.state).name,
                       "board_fault": None if r.fault is None else FaultCode(r.fault).name,
                       "held_still": r.held_still}
                rows.append(row)
                print(json.dumps(row), file=out, flush=True)
    return rows


def summary(rows: list[dict[str, Any]]) -> str:
    """Passed/total (exit 0 and 0 LSB) per arm, move and rate, with the median
    retransmissions per run and how the failed runs ended on the board."""
    lines = ["| arm | move | byte errors each way | passed | retransmissions/run (median) "
             "| failed runs ended |", "|---|---|---:|---:|---:|---|"]
    keys = sorted({(r["arm"], r["move"], r["rate_percent"]) for r in rows},
                  key=lambda k: (k[0], k[1], k[2]))
    for arm, move, rate in keys:
        rs = [r for r in rows if (r["arm"], r["move"], r["rate_percent"]) == (arm, move, rate)]
        good = sum(1 for r in rs if r["ok"] and r["exact"])
        retx = sorted(r["retransmissions"] or 0 for r in rs)
        ends = sorted({f"{r['board_state']}/{r['board_fault']}"
                       f"{'' if r['held_still'] else ' moving'}" for r in rs if not r["ok"]})
        lines.append(f"| {arm} | {move} | {rate:g} % + {rate:g} % | {good}/{len(rs)} | "
                     f"{retx[len(retx) // 2]} | {', '.join(ends) or '-'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m armloop.hil.lossy_stream",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("arm", help="the arm's TOML file")
    ap.add_argument("--rates", default="0.5,1,2,3,5",
                    help="byte error rates in %% (each dropped and corrupted, each way)")
    ap.add_argument("--seeds", type=int, default=3, help="runs per move and rate")
    ap.add_argument("--moves", default=",".join(MOVES), help=f"of {', '.join(MOVES)}")
    args = ap.parse_args(argv)
    try:
        model = load_model(args.arm)
        moves = arm_moves(model)
        cases = [(model, k, moves[k]) for k in args.moves.split(",") if k in moves]
        rows = sweep(cases, [float(x) for x in args.rates.split(",")], args.seeds)
    except ArmloopError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(summary(rows))
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())

