"""``armloop stream``: plan (or read) a move and stream it to the board over the link.

Three sources of motion: ``--from/--to`` (planned like ``armloop plan``), ``--waypoints
FILE`` (TOML or CSV poses, stop at each), ``--planned FILE.csv`` (the CSV ``armloop
plan --csv`` writes, refitted to polynomial pieces). The move becomes the firmware's
fixed-point pieces, is streamed by :mod:`armloop.host.link.streamer` and the command returns
when the board holds the end pose; any fault, refusal, reset or lost link exits
non-zero with a clear message. Ctrl-C stops the move with ``STOP`` and waits for the
board to come to rest; a second Ctrl-C sends ``ESTOP``; either exits 130. A board that
restarted since the host last talked to it is warned about, and named in ``--json`` as
``restart``; one whose pose is not the arm's (a joint unhomed, or a restart with the arm
away from its rest pose) is refused until ``armloop home`` (:mod:`armloop.host.link.homing`).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.firmware_build import wired_board
from armloop.codegen.streaming import board_pieces, default_figures
from armloop.hil.ports import board_port, link_options
from armloop.host.app.commands._common import (
    Ranged,
    add_bare_argument,
    add_input,
    add_link_arguments,
    add_model_argument,
    add_output,
    add_subcommand,
    check_restart,
    model_from_args,
    parse_joint_values,
    print_json,
    remember_board,
    warn,
)
from armloop.host.app.interrupts import InterruptCounter
from armloop.host.app.progress import Progress
from armloop.host.link.homing import require_pose_known
from armloop.host.link.session import BoardLink
from armloop.host.link.streamer import stream_move
from armloop.host.link.telemetry import TelemetryLog
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial
from armloop.host.model.trajectory.planner import SPACES, plan_move
from armloop.host.model.trajectory.profile import PROFILE_NAMES
from armloop.host.model.trajectory.ticks import whole_ticks
from armloop.host.model.trajectory.waypoints import plan_waypoints_for_model

PROFILES = PROFILE_NAMES
#: A refitted --planned move reproduces every sample's position within this (rad): far
#: below a count, far above the CSV's 12 significant digits, and too tight for one
#: polynomial to bridge a break between two of the planner's pieces, so the refit
#: finds the planner's pieces (plus one short Hermite piece where a break falls between
#: two samples).
REFIT_TOLERANCE_RAD = 1e-7
DWELL_S = Ranged(0, 3600, "s", "a hold is streamed as pieces of at most 65,535 control ticks: "
                 "an hour at 1 kHz is 55 of them")


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "stream",
        help="stream a move to the board (pyserial) and wait until it holds the end",
        description="Stream a move to a board running the armloop firmware. The port "
        "opens at 250000 baud (a Uno resets and its bootloader waits about a second); the "
        "board's BANNER must match this arm (protocol version, model hash, joints, rate), "
        "else the command says how to fix it. Pieces go out with sequence numbers, are "
        "retransmitted on loss, and are kept flowing by the board's queue credits. "
        "Without --port: the one Arduino/CH340/FTDI board connected, else the emulated board "
        "(`--port emulated`: the board the arm is wired for, Uno or Mega, running what "
        "`armloop flash` stored for it, with the arm co-simulated at its pins in real time; "
        "--bare for the chip alone). The port is this command's "
        "alone while it runs. Ctrl-C stops the move (STOP) and waits until the board is at "
        "rest; a second Ctrl-C sends ESTOP.",
        example="armloop stream examples/seed_arm.toml --port /dev/ttyACM0 --from 0,0 --to 90,0 "
        "--deg --telemetry run.csv",
    )
    add_model_argument(p)
    add_link_arguments(p)
    src = p.add_argument_group("the move (one of)")
    src.add_argument("--from", dest="q_from", metavar="Q1,Q2,...",
                     help="start pose, joint order (rad unless --deg); with --to")
    src.add_argument("--to", dest="q_to", metavar="Q1,Q2,...", help="target pose")
    add_input(src, "--waypoints", metavar="FILE",
                     help="poses to visit, stopping at each: TOML (poses = [[...], ...], "
                     "optional deg, dwell, profile) or CSV (one pose per row, optional header "
                     "of joint names)")
    add_input(src, "--planned", metavar="FILE.csv",
                     help="a move written by `armloop plan --csv`, refitted to pieces")
    p.add_argument("--deg", action="store_true", help="poses are in degrees")
    p.add_argument("--profile", choices=PROFILES, default="trapezoid",
                   help="velocity profile in joint space (default trapezoid)")
    p.add_argument("--space", choices=SPACES, default="joint",
                   help="joint or task (straight tip line) for --from/--to (default joint)")
    p.add_argument("--dwell", type=DWELL_S, default=None, metavar="S",
                   help="--waypoints: hold each intermediate pose this long (s)")
    add_output(p, "--telemetry", metavar="FILE.csv",
                   help="record the board's JOINTS telemetry (measured, desired, effort)")
    p.add_argument("--clear-fault", action="store_true",
                   help="clear a latched fault (or leave LIMP) before streaming")
    add_bare_argument(p)
    p.add_argument("--json", action="store_true", help="machine-readable summary")
    p.set_defaults(func=run)


# ----------------------------------------------------------------------------- inputs


def _number_row(row: list[str]) -> list[float] | None:
    try:
        return [float(x) for x in row]
    except ValueError:
        return None


def load_waypoints(path: str | Path, model: ArmModel, deg: bool = False
                   ) -> tuple[np.ndarray, float | list[float], str | None]:
    """Poses (m, n) in rad, dwell (s) and profile (None: not given) from a TOML or CSV file.

    TOML: ``poses = [[q1, q2, ...], ...]``, optional ``deg = true``, ``dwell`` (one value
    or one per pose), ``profile``. CSV: one pose per row; an optional first row of the
    model's joint names, in joint order.
    """
    path = Path(path)
    if not path.is_file():
        raise ArmloopError(f"{path}: no such file")
    dwell: float | list[float] = 0.0
    profile = None
    if path.suffix.lower() == ".toml":
        try:
            data = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ArmloopError(f"{path}: not valid TOML: {exc}") from None
        unknown = set(data) - {"poses", "deg", "dwell", "profile"}
        if unknown:
            raise ArmloopError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}; "
                               f"expected poses, deg, dwell, profile")
        rows = data.get("poses")
        if not isinstance(rows, list) or not all(isinstance(r, list) for r in rows):
            raise ArmloopError(f"{path}: poses: a list of poses, each a list of "
                               f"{model.n} numbers")
        deg = data.get("deg", deg)
        if not isinstance(deg, bool):
            raise ArmloopError(f"{path}: deg: true or false, got {deg!r}")
        dwell = data.get("dwell", 0.0)
        for d in dwell if isinstance(dwell, list) else [dwell]:
            if isinstance(d, bool) or not isinstance(d, int | float):
                raise ArmloopError(f"{path}: dwell: a number of seconds (or one per pose), "
                                   f"got {d!r}")
            problem = DWELL_S.problem(d)
            if problem:
                raise ArmloopError(f"{path}: dwell {d:g}: {problem}")
        profile = data.get("profile")
        if profile is not None and profile not in PROFILES:
            raise ArmloopError(f"{path}: profile: {profile!r} is not one of "
                               f"{', '.join(PROFILES)}")
        try:
            poses = [[float(x) for x in r] for r in rows]
        except (TypeError, ValueError):
            raise ArmloopError(f"{path}: poses: every value must be a number") from None
    else:
        try:
            with path.open(newline="", encoding="utf-8") as f:
                table = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ArmloopError(f"{path}: not a CSV file: {exc}") from None
        if table and _number_row(table[0]) is None:
            header = [c.strip() for c in table[0]]
            if header != model.joint_names:
                raise ArmloopError(f"{path}: header {header} must name the joints "
                                   f"{model.joint_names} in order")
            table = table[1:]
        poses = []
        for i, r in enumerate(table):
            vals = _number_row(r)
            if vals is None:
                raise ArmloopError(f"{path}: row {i + 1}: not a list of numbers: {r}")
            poses.append(vals)
    if len(poses) < 2:
        raise ArmloopError(f"{path}: need at least two poses, got {len(poses)}")
    for i, q in enumerate(poses):
        if len(q) != model.n:
            raise ArmloopError(f"{path}: pose {i}: expected {model.n} joint values, got "
                               f"{len(q)}")
    arr = np.array(poses, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ArmloopError(f"{path}: poses must be finite numbers")
    return (np.radians(arr) if deg else arr), dwell, profile


def _read_planned(path: Path, model: ArmModel
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if not path.is_file():
        raise ArmloopError(f"{path}: no such file")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.reader(f)
            try:
                header = next(reader)
            except StopIteration:
                raise ArmloopError(f"{path}: empty file") from None
            rows = [r for r in reader if r]
    except (csv.Error, UnicodeDecodeError) as exc:
        raise ArmloopError(f"{path}: not a CSV file: {exc}") from None
    col = {name.strip(): i for i, name in enumerate(header)}
    need = ["t"] + [f"{n}.{c}" for n in model.joint_names for c in ("q", "qd", "qdd")]
    missing = [c for c in need if c not in col]
    if missing:
        raise ArmloopError(f"{path}: missing column(s) {', '.join(missing)}: expected the CSV "
                           f"`armloop plan --csv` writes for {model.name}")
    try:
        data = np.array([[float(r[i]) for i in range(len(header))] for r in rows])
    except (ValueError, IndexError):
        raise ArmloopError(f"{path}: every row needs {len(header)} numbers") from None
    if data.shape[0] < 2 or not np.all(np.isfinite(data)):
        raise ArmloopError(f"{path}: need at least two rows of finite numbers")
    t = data[:, col["t"]]
    if np.any(np.diff(t) <= 0):
        raise ArmloopError(f"{path}: t must increase strictly from row to row")
    q = np.stack([data[:, col[f"{n}.q"]] for n in model.joint_names], axis=1)
    qd = np.stack([data[:, col[f"{n}.qd"]] for n in model.joint_names], axis=1)
    qdd = np.stack([data[:, col[f"{n}.qdd"]] for n in model.joint_names], axis=1)
    return t - t[0], q, qd, qdd


def _fit_span(t: np.ndarray, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, tol: float
              ) -> np.ndarray | None:
    """Coefficients (ascending, local time) of the lowest degree <= 5 polynomial that
    reproduces ``q`` within ``tol``, fitted by least squares to ``q``, ``qd`` and ``qdd``
    (so a span of two samples is a quintic Hermite piece); None if none does."""
    tau = t - t[0]
    s = tau[-1]
    x = tau[:, None] / s
    for d in range(0, 6):
        k = np.arange(d + 1)
        vq = x ** k
        vd = k * x ** np.maximum(k - 1, 0)
        vdd = k * (k - 1) * x ** np.maximum(k - 2, 0)
        c, *_ = np.linalg.lstsq(np.vstack([vq, vd, vdd]),
                                np.concatenate([q, qd * s, qdd * s * s]), rcond=None)
        if np.max(np.abs(vq @ c - q)) <= tol:
            return c / s ** k
    return None


def refit_planned(path: str | Path, model: ArmModel) -> PiecewisePolynomial:
    """The move in an ``armloop plan --csv`` file as polynomial pieces, or a clear refusal.

    Spans of samples are grown greedily (gallop, then bisect) as long as one polynomial
    of degree <= 5 reproduces every sample's position within :data:`REFIT_TOLERANCE_RAD`;
    each span becomes a piece. The move must start and end at rest and stay within the
    position and velocity limits.
    """
    path = Path(path)
    t, q, qd_all, qdd_all = _read_planned(path, model)
    tol = REFIT_TOLERANCE_RAD
    for i in range(t.size):
        model.check_within_limits(q[i], f"{path}: the pose at t = {t[i]:g} s")
    over = np.argwhere(np.abs(qd_all) > model.v_max * (1 + 1e-6))
    if over.size:
        i, j = over[0]
        raise ArmloopError(f"{path}: {model.joint_names[j]} moves at "
                           f"{abs(qd_all[i, j]):.4g} rad/s at t = {t[i]:g} s, above its "
                           f"v_max of {model.v_max[j]:g} rad/s")
    rest = max(np.max(np.abs(qd_all[0])), np.max(np.abs(qd_all[-1])))
    if rest > 1e-9:
        raise ArmloopError(f"{path}: the move must start and end at rest (joint "
                           f"velocity {rest:.3g} rad/s at an end)")

    def fit(i: int, j: int) -> np.ndarray | None:
        cs = []
        for jj in range(model.n):
            c = _fit_span(t[i:j + 1], q[i:j + 1, jj], qd_all[i:j + 1, jj],
                          qdd_all[i:j + 1, jj], tol)
            if c is None:
                return None
            cs.append(c)
        deg = max(c.size for c in cs)
        return np.array([np.pad(c, (0, deg - c.size)) for c in cs])

    pieces: list[FloatPiece] = []
    i = 0
    last = t.size - 1
    while i < last:
        good_j, good = i + 1, fit(i, i + 1)
        if good is None:
            raise ArmloopError(f"{path}: the samples at t = {t[i]:g} s and {t[i + 1]:g} s "
                               f"do not fit one polynomial of degree <= 5 within "
                               f"{REFIT_TOLERANCE_RAD:g} rad: not a move `armloop plan` "
                               f"wrote")
        step = 2
        bad_j = None
        while good_j < last:  # gallop, then bisect, for the longest span that fits
            j = min(i + step, last)
            c = fit(i, j)
            if c is None:
                bad_j = j
                break
            good_j, good = j, c
            step *= 2
        while bad_j is not None and bad_j - good_j > 1:
            mid = (good_j + bad_j) // 2
            c = fit(i, mid)
            if c is None:
                bad_j = mid
            else:
                good_j, good = mid, c
        pieces.append(FloatPiece(float(t[good_j] - t[i]), good))
        i = good_j
    return PiecewisePolynomial(pieces)


def trajectory_from_args(args: argparse.Namespace, model: ArmModel) -> tuple[Any, str]:
    """The move the arguments ask for (PiecewisePolynomial, rad/s) and a one-line summary."""
    given = [name for name, v in (("--from/--to", args.q_from or args.q_to),
                                  ("--waypoints", args.waypoints),
                                  ("--planned", args.planned)) if v]
    if len(given) != 1:
        raise ArmloopError("give the move as exactly one of --from/--to, --waypoints or "
                           f"--planned (got {', '.join(given) or 'none'})")
    if args.q_from or args.q_to:
        if not (args.q_from and args.q_to):
            raise ArmloopError("--from and --to go together")
        q0 = parse_joint_values(args.q_from, model.n, args.deg, "--from")
        q1 = parse_joint_values(args.q_to, model.n, args.deg, "--to")
        mv = plan_move(model, q0, q1, profile=args.profile, space=args.space)
        where = "straight tip line" if mv.space == "task" else f"{mv.profile} in joint space"
        return mv.trajectory, where
    if args.waypoints:

        poses, dwell, profile = load_waypoints(args.waypoints, model, args.deg)
        if args.dwell is not None:
            dwell = args.dwell
        wp = plan_waypoints_for_model(model, poses, profile=profile or args.profile,
                                      dwell=dwell)
        return wp.trajectory, f"{len(poses)} waypoints ({profile or args.profile})"
    pp = refit_planned(args.planned, model)
    return pp, f"planned move from {args.planned} ({len(pp.pieces)} refitted pieces)"


# ----------------------------------------------------------------------------- run


def run(args: argparse.Namespace) -> int:

    model = model_from_args(args)
    pp, what = trajectory_from_args(args, model)
    pieces, merged = board_pieces(model, pp)
    if (merged.trajectory.duration > whole_ticks(pp.duration, model.control.rate_hz)
            * (1 + 1e-9) and not args.json):  # more than the end's rounding to a tick
        warn(f"the move is re-timed {merged.stretch:.3g} times slower ({pp.duration:.3f} -> "
             f"{merged.trajectory.duration:.3f} s): its pieces could not otherwise all last "
             f"the {default_figures(model).min_piece_ticks} ticks the board's queue needs "
             "to be refilled in time (docs/firmware.md, queue depth and the shortest piece)")
    pp = merged.trajectory
    log = TelemetryLog.for_model(model)
    name = Path(args.model).name
    emulated: list[Any] = []
    with board_port(args.port, model=None if args.bare else model,
                    on_emulated=emulated.append, board=wired_board(model)) as port:
        link = BoardLink.open(port, model, name, baud=args.baud, telemetry=log,
                              no_reset=args.no_reset, **link_options(port))
        try:
            b = link.banner
            restart = check_restart(port, link)
            remember_board(port, link)
            if not args.json:
                print(f"{model.name}: board on {port} (boot id {b.boot_id}, queue of "
                      f"{b.queue_depth} pieces, {b.rate_mhz / 1000:g} Hz); {what}: "
                      f"{len(pieces)} pieces, {pp.duration:.3f} s", file=sys.stderr)
            if restart is not None:
                warn(restart.message(model, name))
            link.prepare(clear_fault=args.clear_fault)
            require_pose_known(link, model, name, port, restart)
            bar = Progress(sys.stderr)
            try:
                with InterruptCounter() as interrupts:
                    result = stream_move(link, pieces, bar.update, interrupts=interrupts,
                                         on_notice=bar.interject)
            finally:
                bar.close()
        except BaseException:
            remember_board(port, link, model)
            link.close()
            if args.telemetry:  # what was recorded up to the failure, without hiding it
                try:
                    log.to_csv(args.telemetry)
                except ArmloopError as exc:
                    print(f"armloop: note: telemetry not saved: {exc}", file=sys.stderr)
            raise
        remember_board(port, link, model)
        link.close()
    if args.telemetry:
        try:
            log.to_csv(args.telemetry)
        except ArmloopError as exc:
            raise ArmloopError(f"the move completed ({result.pieces} pieces, board "
                               f"{result.final_state}) but its telemetry was not saved: "
                               f"{exc}") from None
    info = result.as_dict()
    tracking = log.tracking()
    info.update(model=model.name, port=port, move=what, duration=pp.duration,
                telemetry=args.telemetry, boot_id=b.boot_id,
                restart=None if restart is None else restart.as_dict(model, name),
                tracking=tracking,
                emulated_board=emulated[0].figures() if emulated else None)
    if args.json:
        print_json(info)
        return 0
    st = result.stats
    rtt = f", RTT median {st['rtt_median_ms']:.1f} ms" if "rtt_median_ms" in st else ""
    print(f"done: {result.pieces} pieces in {result.frames} frames, {result.ticks} ticks "
          f"({result.ticks / model.control.rate_hz:.3f} s); {st['retransmissions']} "
          f"retransmissions{rtt}; board {result.final_state}")
    if tracking is not None:
        print("tracking error, desired − measured (telemetry, "
              f"{tracking['rows']} rows in motion): " + ", ".join(
                  f"{n} peak {p:.3f}° final {f:+.3f}°" for n, p, f in zip(
                      model.joint_names, tracking["peak_deg"], tracking["final_deg"],
                      strict=True)))
    if emulated:
        print(f"emulated {emulated[0].board}: the arm co-simulated at its pins from "
              f"{emulated[0].figures()['start_pose_deg']}° (--bare: the chip alone)")
    if args.telemetry:
        print(f"wrote {args.telemetry} ({len(log.rows)} telemetry rows)")
    return 0

