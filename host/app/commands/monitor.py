"""``armloop monitor``: watch a board's telemetry live, record it, plot a recorded run.

With ``--port`` it opens a session (HELLO; heartbeats keep it alive, nothing is
moved), prints the banner, state changes, faults and telemetry lines, and records
every ``JOINTS`` report; ``--replay FILE.csv`` plots a file written by ``--csv`` or
by ``armloop stream --telemetry`` instead. ``--plot`` draws measured against desired
position and the effort, per joint. The banner line names the board's last reset
cause; a board that restarted since the host last talked to it is warned about (its
quadrature joints lost their pose).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.firmware_build import wired_board
from armloop.hil.ports import EMULATED, board_port, link_options
from armloop.host.app.commands._common import (
    BAUD,
    Ranged,
    add_bare_argument,
    add_input,
    add_no_reset_argument,
    add_output,
    add_subcommand,
    check_restart,
    model_path,
    remember_board,
    warn,
)
from armloop.host.link.errors import code_name
from armloop.host.link.messages import Fault, FaultCode, State, Status
from armloop.host.link.resets import reset_cause_text
from armloop.host.link.session import BoardLink
from armloop.host.link.telemetry import TelemetryLog
from armloop.host.model.arm import load_model
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plotting import pyplot, save_atomic

PRINT_PERIOD_S = 0.2  # live lines on the terminal: 5 a second
DURATION_S = Ranged(0, 43_200, "s", "12 h: telemetry is kept in memory until the end, 50 rows "
                    "a second, about 200 MB an hour", lo_open=True)


def register(sub) -> None:
    p = add_subcommand(
        sub,
        "monitor",
        help="live telemetry from the board; CSV and a plot of measured vs desired",
        description="Open a session with the board on --port (or replay a recorded CSV), "
        "print its banner, state changes, faults and joint telemetry as it comes, and on "
        "exit (--duration, or Ctrl-C) write the telemetry as CSV and plot each joint's "
        "measured and desired position and its effort. With --model the banner is checked "
        "and values are in degrees and N·m; without, in encoder counts.",
        example="armloop monitor --port /dev/ttyACM0 --duration 5 --csv run.csv --plot run.png",
    )
    p.add_argument("--port", metavar="PORT",
                   help="serial port, or 'emulated': the simavr rig's board the --model arm "
                   "is wired for (Uno or Mega; the Uno with --bare and no --model)")
    p.add_argument("--baud", type=BAUD, default=250000,
                   help="baud rate (default 250000, the firmware's)")
    add_no_reset_argument(p)
    p.add_argument("--model", metavar="ARM.toml", type=model_path("--model"),
                   help="the arm (checks the banner; SI units); a path or a shipped example")
    p.add_argument("--duration", type=DURATION_S, metavar="S",
                   help="stop after S seconds (at most 12 h)")
    add_output(p, "--csv", metavar="FILE", help="write the telemetry to FILE")
    add_output(p, "--plot", metavar="FILE.png", help="plot measured vs desired per joint")
    add_input(p, "--replay", metavar="FILE.csv",
                   help="plot a recorded telemetry CSV instead of reading a port")
    p.add_argument("--quiet", action="store_true", help="no live lines")
    add_bare_argument(p)
    p.set_defaults(func=run)


# ----------------------------------------------------------------------------- plotting


def read_telemetry_csv(path: str | Path) -> tuple[list[str], dict[str, list[float]]]:
    """Joint names and columns (as floats) of a telemetry CSV (``TelemetryLog.to_csv``)."""
    path = Path(path)
    if not path.is_file():
        raise ArmloopError(f"{path}: no such file")
    try:
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            header = [c for c in (reader.fieldnames or [])]
            rows = list(reader)
    except (csv.Error, UnicodeDecodeError) as exc:
        raise ArmloopError(f"{path}: not a CSV file: {exc}") from None
    names = [c[:-len(".q_des_q8")] for c in header if c.endswith(".q_des_q8")]
    if not names or "tick" not in header:
        raise ArmloopError(f"{path}: not a telemetry CSV (needs tick and <joint>.q_des_q8 "
                           f"columns)")
    if not rows:
        raise ArmloopError(f"{path}: no telemetry rows")
    cols: dict[str, list[float]] = {}
    for c in header:
        if c == "state":
            continue
        try:
            cols[c] = [float(r[c]) for r in rows]
        except (TypeError, ValueError):
            raise ArmloopError(f"{path}: column {c}: not numbers") from None
    return names, cols


def plot_telemetry(names: list[str], cols: dict[str, list[float]], path: str | Path,
                   title: str = "") -> Path:
    """Measured vs desired position and the effort of each joint, against time (PNG)."""

    plt = pyplot()
    si = all(f"{n}.q" in cols for n in names)
    t = np.array(cols["t"] if "t" in cols else cols["tick"])
    t = t - t[0]
    fig, axes = plt.subplots(2, len(names), figsize=(5 * len(names), 6), squeeze=False,
                             sharex=True)
    for j, n in enumerate(names):
        ax = axes[0, j]
        if si:
            q, qd = np.degrees(cols[f"{n}.q"]), np.degrees(cols[f"{n}.q_des"])
            unit = "°"
        else:
            q, qd = np.array(cols[f"{n}.q_q8"]) / 256, np.array(cols[f"{n}.q_des_q8"]) / 256
            unit = "counts"
        ax.plot(t, qd, label="desired", lw=1.5)
        ax.plot(t, q, label="measured", lw=1.0, ls="--")
        ax.set_title(n)
        ax.set_ylabel(f"position ({unit})")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        ax = axes[1, j]
        if f"{n}.effort" in cols:
            ax.plot(t, cols[f"{n}.effort"], color="C2")
            ax.set_ylabel("effort (N·m)")
        else:
            ax.plot(t, np.array(cols[f"{n}.effort_raw"]) / 32767, color="C2")
            ax.set_ylabel("effort (fraction of torque limit)")
        ax.set_xlabel("time (s)" if "t" in cols else "ticks")
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_atomic(fig, path)


# ----------------------------------------------------------------------------- live


def _line(row: dict[str, Any], names: list[str], si: bool) -> str:
    parts = [f"tick {row['tick']:>8}", f"{row['state']:<8}"]
    for n in names:
        if si:
            parts.append(f"{n} {math.degrees(row[f'{n}.q']):8.3f}° "
                         f"(want {math.degrees(row[f'{n}.q_des']):8.3f}°) "
                         f"{row[f'{n}.effort']:+7.3f} N·m")
        else:
            parts.append(f"{n} {row[f'{n}.q_q8'] / 256:9.2f} (want "
                         f"{row[f'{n}.q_des_q8'] / 256:9.2f}) {row[f'{n}.effort_raw']:+6d}")
    return "  ".join(parts)


def monitor(port: str, model: Any = None, model_name: str = "the model", baud: int = 250000,
            duration: float | None = None, out: Any = None, no_reset: bool = False) -> Any:
    """Watch the board on ``port``; the :class:`TelemetryLog` recorded (until ``duration``
    s have passed, or Ctrl-C). Live lines go to ``out`` (None: quiet); a restart of the
    board since the last session on ``port`` is a warning on stderr either way."""

    log = TelemetryLog.for_model(model) if model is not None else None
    link = BoardLink.open(port, model, model_name, baud=baud, telemetry=log,
                          no_reset=no_reset, **link_options(port))
    try:
        b = link.banner
        restart = check_restart(port, link)
        remember_board(port, link)
        if log is None:
            log = TelemetryLog.for_joints(b.n_joints)
            log.rate_hz = b.rate_mhz / 1000.0
            link.telemetry = log
        si = model is not None
        if out is not None:
            print(f"board on {port}: boot id {b.boot_id} (reset cause "
                  f"{reset_cause_text(b.reset_cause)}), protocol v{b.version}, "
                  f"{b.n_joints} joints at {b.rate_mhz / 1000:g} Hz, queue of {b.queue_depth}, "
                  f"model {b.model_hash.hex()}", file=out, flush=True)
        if restart is not None:
            warn(restart.message(model, model_name if model is not None else "ARM.toml"))
        last_print = -math.inf
        last_state = None

        def on_message(msg: Any) -> None:
            nonlocal last_state
            if out is None:
                return
            if isinstance(msg, Fault):
                print(f"FAULT {code_name(FaultCode, msg.code)} at tick {msg.tick} (joint "
                      f"{msg.joint}, detail {msg.detail})", file=out, flush=True)
            if isinstance(msg, Status) and msg.state != last_state:
                last_state = msg.state
                print(f"state {code_name(State, msg.state)} (fault "
                      f"{code_name(FaultCode, msg.fault)}, queue {msg.queue_used}, overruns "
                      f"{msg.overruns}, rx bad crc {msg.rx_bad_crc})", file=out, flush=True)

        def on_row(row: dict[str, Any]) -> None:
            nonlocal last_print
            now = time.monotonic()
            if out is not None and now - last_print >= PRINT_PERIOD_S:
                last_print = now
                print(_line(row, log.joint_names, si), file=out, flush=True)

        link.on_message = on_message
        link.on_row = on_row
        end = math.inf if duration is None else link.clock() + duration
        try:
            while link.clock() < end:
                link.poll(0.01)
        except KeyboardInterrupt:
            pass
    finally:
        remember_board(port, link)
        link.close()
    return log


def run(args: argparse.Namespace) -> int:
    if bool(args.port) == bool(args.replay):
        raise ArmloopError("give --port to watch a board, or --replay FILE.csv to plot one")
    if args.replay:
        if not args.plot:
            raise ArmloopError("--replay needs --plot FILE.png")
        names, cols = read_telemetry_csv(args.replay)
        plot_telemetry(names, cols, args.plot, title=Path(args.replay).name)
        print(f"wrote {args.plot}")
        return 0

    model = None
    if args.model:

        model = load_model(args.model)
    if args.port == EMULATED and model is None and not args.bare:
        raise ArmloopError("--port emulated runs the arm at the board's pins from its model: "
                           "give --model ARM.toml (the arm `armloop flash` wrote the firmware "
                           "for), or --bare for the chip alone")
    with board_port(args.port, model=None if args.bare else model,
                    board=wired_board(model) if model is not None else "uno") as port:
        log = monitor(port, model, Path(args.model).name if args.model else "the model",
                      args.baud, args.duration, None if args.quiet else sys.stdout,
                      no_reset=args.no_reset)
    if args.csv:
        log.to_csv(args.csv)
        print(f"wrote {args.csv} ({len(log.rows)} rows)")
    if args.plot:
        if not log.rows:
            raise ArmloopError("no telemetry arrived: nothing to plot")
        names, cols = log.joint_names, {c: [float(r[c]) for r in log.rows]
                                        for c in log.columns() if c != "state"}
        plot_telemetry(names, cols, args.plot, title=f"board on {port}")
        print(f"wrote {args.plot}")
    return 0
