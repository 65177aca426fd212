"""``armloop demo``: the model side of armloop end to end, with a report.

Steps, each printed as it runs: the seed's figures; the seed's moves planned with
every profile; joint- against task-space paths; closed-loop simulation (step
against the full stack, with the non-idealities); loop analysis; the fixed-point
layer measured on the emulated ATmega328P when the AVR toolchain and simavr are
installed. Writes PNG plots and ``report.md`` to the output folder.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armloop.codegen.firmware_build import build_firmware, check_isr_code, load_board, wired_board
from armloop.hil.flash import flash_port
from armloop.hil.moves import joint_target, start_pose
from armloop.hil.runtime_sim import measure_model
from armloop.hil.session import run_emulated_demo
from armloop.hil.targets.native_control import NativeControl, check_target
from armloop.host.app.commands.monitor import plot_telemetry, read_telemetry_csv
from armloop.host.app.commands.sim import plot as plot_sim
from armloop.host.app.seedcheck import run_all
from armloop.host.link.session import BoardLink
from armloop.host.link.streamer import fixed_pieces, stream_move
from armloop.host.link.telemetry import TelemetryLog
from armloop.host.model.analysis import analyze, bode_plot
from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import (
    headline_model,
    headline_poses,
    headline_table,
    simulate,
    trapezoid_reference,
)
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import write_text_atomic
from armloop.host.model.kinematics import forward, joint_positions
from armloop.host.model.plotting import plot_trajectory
from armloop.host.model.trajectory.planner import dense_times, plan_move
from armloop.host.model.trajectory.profile import PROFILE_NAMES


@dataclass
class Report:
    """A Markdown report assembled step by step; written atomically at the end."""

    title: str
    lines: list[str] = field(default_factory=list)

    def section(self, heading: str) -> None:
        self.lines += ["", f"## {heading}", ""]

    def add(self, *lines: str) -> None:
        self.lines.extend(lines)

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.lines.append("| " + " | ".join(header) + " |")
        self.lines.append("|" + "---|" * len(header))
        for r in rows:
            self.lines.append("| " + " | ".join(r) + " |")

    def write(self, path: Path) -> Path:
        return write_text_atomic(path, f"# {self.title}\n" + "\n".join(self.lines) + "\n")


Step = Callable[[ArmModel, Path, Report], str]


def step_seed_figures(model: ArmModel, out: Path, report: Report) -> str:

    results = run_all()
    bad = [r for r in results if not r.ok]
    report.section("The seed article's figures")
    report.add(f"{len(results) - len(bad)} of {len(results)} figures reproduced "
               "(`armloop seed-check` lists them all).", "")
    report.table(["figure", "model", "seed", ""],
                 [[r.figure, f"{r.value:.6g}", f"{r.seed:.6g}", "ok" if r.ok else "**FAIL**"]
                  for r in results])
    return f"{len(results) - len(bad)}/{len(results)} seed figures reproduced"


def step_profiles(model: ArmModel, out: Path, report: Report) -> str:
    q0 = start_pose(model)
    q1 = joint_target(model, q0)
    report.section(f"The joint move ({model.joint_names[0]} {np.degrees(q0[0]):.1f}° → "
                   f"{np.degrees(q1[0]):.1f}°; the seed arm's 90° shoulder move), three "
                   "profiles")
    rows = []
    for profile in PROFILE_NAMES:
        move = plan_move(model, q0, q1, profile=profile)
        s = move.trajectory.sample(dense_times(move.trajectory, 1e-3))
        png = plot_trajectory(s, model.joint_names, out / f"move_{profile}.png",
                              f"{model.name}: joint move, {profile}")
        rows.append([profile, f"{move.duration:.4f}", f"{np.abs(s.qd[:, 0]).max():.4f}",
                     f"{np.abs(s.qdd[:, 0]).max():.4f}", str(len(move.trajectory.pieces)),
                     f"![]({png.name})"])
    report.table(["profile", "duration (s)", "peak v (rad/s)", "peak a (rad/s²)", "pieces",
                  "plot"], rows)
    return "; ".join(f"{r[0]} {r[1]} s" for r in rows)


def step_paths(model: ArmModel, out: Path, report: Report) -> str:
    if model.n != 2:
        return "skipped (the seed's comparison is for a 2-link arm)"
    q0 = np.radians([30.0, 45.0])
    q1 = np.radians([-30.0, 45.0])
    joint = plan_move(model, q0, q1, profile="quintic", space="joint")
    line = plan_move(model, q0, q1, space="task")
    js = joint.trajectory.sample(dense_times(joint.trajectory, 2e-3))
    ls = line.trajectory.sample(dense_times(line.trajectory, 2e-3))
    mid_joint = forward(model.lengths, (q0 + q1) / 2)
    mid_line = (forward(model.lengths, q0) + forward(model.lengths, q1)) / 2
    gap = float(np.hypot(*(mid_joint - mid_line)))
    png = plot_trajectory(
        ls, model.joint_names, out / "paths_joint_vs_task.png",
        "(30°, 45°) → (−30°, 45°): straight tip line (left) and both tip paths",
        {"joint-space interpolation": forward(model.lengths, js.q),
         "task-space straight line": forward(model.lengths, ls.q)},
        [joint_positions(model.lengths, q0), joint_positions(model.lengths, q1)],
    )
    report.section("Joint-space against task-space interpolation")
    report.add(f"Midpoints differ by {gap * 1000:.1f} mm (seed: 43.4 mm). The straight line "
               f"takes {line.duration:.4f} s under the joint limits; the joint-space quintic "
               f"{joint.duration:.4f} s.", "", f"![]({png.name})")
    return f"midpoints {gap * 1000:.1f} mm apart"


def step_closed_loop(model: ArmModel, out: Path, report: Report) -> str:

    rows = headline_table(model)
    m = headline_model(model)
    q0, q1 = headline_poses(m)
    traj = trapezoid_reference(m, q0, q1)
    base = ("viscous", "coulomb", "quantization")
    for name, ref in (("step", q1), ("full_stack", traj)):
        r = simulate(m, ref, traj.duration + 1.0, "pid+computed-torque", base, q0=q0)
        plot_sim(r, str(out / f"closed_loop_{name}.png"))
    count = math.degrees(model.joints[0].encoder.resolution)
    report.section("Closed loop: the target written straight in, against the full stack")
    report.add(f"The first joint {math.degrees(q0[0]):g}° → {math.degrees(q1[0]):.1f}° (the "
               "seed arm's 90° shoulder move) on the simulated arm (full dynamics, viscous and "
               "Coulomb friction, encoder quantisation), PID with computed-torque feedforward. "
               f"One encoder count is {count:.4f}°.", *rows.notes, "")
    table = []
    for row in rows:
        j = row.metrics[0]
        settle = "never" if not math.isfinite(j.settling_time) else f"{j.settling_time:.3f}"
        table.append([row.label, f"{math.degrees(j.peak_error):.4f}",
                      f"{math.degrees(j.overshoot):.4f}", settle,
                      f"{math.degrees(j.residual_vibration):.4f}", f"{j.peak_torque:.3f}"])
    report.table(["run", "peak error (°)", "overshoot (°)", "settles (s)",
                  "residual p-p (°)", "peak torque (N·m)"], table)
    report.add("", "![step](closed_loop_step.png)", "", "![full stack](closed_loop_full_stack.png)")
    full = rows[1].metrics[0]
    step = rows[0].metrics[0]
    return (f"step overshoot {math.degrees(step.overshoot):.2f}°, full stack "
            f"{math.degrees(full.overshoot):.4f}° ({full.overshoot / math.radians(count):.2f} "
            "counts)")


def step_analysis(model: ArmModel, out: Path, report: Report) -> str:

    analyses = analyze(model)
    bode_plot(analyses, str(out / "bode.png"))
    report.section("Loop analysis: phase margin with the sampling delay")
    report.add("Each joint linearised at the zero pose; the 1.5-period rule beside the exact "
               "sampled loop (ZOH plant, the firmware's PID, the computation delay).", "")
    rows = []
    for ja in analyses:
        for r in ja.rows:
            rows.append([ja.joint, f"{r.rate_hz:g}",
                         f"{r.rule.phase_margin:.1f}", f"{r.discrete.phase_margin:.1f}",
                         f"{r.discrete.gain_margin:.2f}", "yes" if r.discrete_stable else "NO",
                         r.warning or ""])
    report.table(["joint", "rate (Hz)", "PM 1.5T rule (°)", "PM sampled (°)", "GM sampled",
                  "stable", "note"], rows)
    report.add("", "![Bode plot](bode.png)")
    here = [r for ja in analyses for r in ja.rows if r.rate_hz == model.control.rate_hz]
    pm = ", ".join(f"{r.discrete.phase_margin:.1f}°" for r in here)
    return f"sampled phase margin at {model.control.rate_hz:g} Hz: {pm or 'n/a'}"


def step_firmware(model: ArmModel, out: Path, report: Report) -> str:

    board = load_board(wired_board(model))
    fw = build_firmware(model, board, out / "firmware")
    isr_code = check_isr_code(fw.elf)
    # the probe bench runs the ATmega328P's; the Mega's tick is measured in the emulated run
    isr = measure_model(model, board=board.name) if board.mcu == "atmega328p" else None
    report.section(f"Generated firmware for the board the arm is wired for ({board.name})")
    clean = not (isr_code["forbidden"] or isr_code["indirect"] or isr_code["allocators"])
    report.add(f"Generated from the model and built with avr-gcc (`-Wall -Wextra -Werror`): "
               f"`{Path(fw.elf).name}`, `{Path(fw.hex).name}` in `firmware/`.", "")
    report.table(["figure", "value"], [
        ["flash", f"{fw.flash} / {fw.flash_budget} bytes"],
        ["RAM (static)", f"{fw.ram} / {fw.ram_budget} bytes"],
        ["piece queue", f"{fw.queue_depth} slots"],
        ["control tick", "no float, no division, no allocation" if clean else "**PROBLEM**"],
        *([["worst tick on simavr", f"{isr['worst_cycles']} cycles ({isr['cpu_share']:.1%} "
                                    f"of a {isr['rate_hz']:g} Hz tick)"],
           ["overruns", str(isr["overruns"])]] if isr is not None else
          [["worst tick on simavr", "in the emulated board's run below"]]),
    ])
    if isr is None:
        return f"flash {fw.flash} B, RAM {fw.ram} B"
    return (f"flash {fw.flash} B, RAM {fw.ram} B, worst tick {isr['worst_cycles']} cycles "
            f"({isr['cpu_share']:.1%})")


def step_native_equivalence(model: ArmModel, out: Path, report: Report) -> str:

    vectors = 20_000
    result = check_target(NativeControl(model), model, vectors)
    report.section("Native tier: generated C against the integer reference")
    report.add(f"The generated C built as a host library and driven with {vectors} random and "
               "edge vectors per function (`armloop hil ARM.toml --target native` runs more).",
               "")
    report.table(["function", "vectors", "mismatches"],
                 [[fn, str(r["vectors"]), str(r["mismatches"])] for fn, r in result.items()])
    bad = sum(r["mismatches"] for r in result.values())
    return f"{sum(r['vectors'] for r in result.values())} vectors, {bad} mismatches"


def step_emulated_board(model: ArmModel, out: Path, report: Report) -> str:

    r = run_emulated_demo(model, out)
    report.section("On the emulated Arduino Uno: flash, stream, the arm at the pins")
    report.add("The product firmware flashed into the emulated Uno through Optiboot and "
               "avrdude, the seed's moves streamed over the serial link (pyserial on the "
               "emulator's pty), the arm simulated in Python at the chip's pins (PWM and "
               "direction in, quadrature edges out), and the same run predicted by the "
               "integer reference.", "")
    rows = [["moves", ", ".join(m["name"] + (f" (**{m['error']}**)" if m["error"] else "")
                                for m in r["moves"])],
            ["ticks compared", str(r["ticks"])],
            ["largest difference from the prediction",
             f"{r['max_count_diff']} counts, {r['max_duty_diff']} duty steps"],
            ["peak tracking error", ", ".join(f"{x:.3f}°" for x in
                                              r["tracking"]["peak_error_deg"])],
            ["final pose (counts)", str(r["tracking"]["final_counts"])],
            ["worst tick", f"{r['isr']['worst_cycles']} of {r['isr']['period']} cycles, "
                           f"jitter {r['isr']['jitter_pp']} cycles p-p"],
            ["flash / RAM", f"{r['flash']['flash_bytes']} / {r['flash']['flash_budget']} B, "
                            f"{r['flash']['ram_bytes']} / {r['flash']['ram_budget']} B"],
            ["stack (deepest of the run)", f"{r['stack']['bytes']} of the "
                                           f"{r['stack']['reserve']} B kept for it"],
            ["emulation speed", f"{r['speed']:.2f}× real time "
                                f"({r['emulated_s']:.1f} s emulated)"]]
    report.table(["figure", "value"], rows)
    report.add("", *(f"![]({Path(p).name})" for p in r["plots"]))
    bad = [m for m in r["moves"] if m["error"]]
    if r["stack"]["bytes"] > r["stack"]["reserve"]:
        raise ArmloopError(f"the stack reached {r['stack']['bytes']} B, more than the "
                           f"{r['stack']['reserve']} B the Uno keeps for it (stack_reserve in "
                           "firmware/boards/uno.toml): measure it again and raise the reserve")
    if bad or r["max_count_diff"] > 1:

        raise ArmloopError(f"the emulated board did not match the model: {bad or r}")
    return (f"{len(r['moves'])} moves streamed, {r['ticks']} ticks, "
            f"{r['max_count_diff']} counts from the prediction, speed {r['speed']:.2f}×")


def real_board_step(port: str) -> Step:
    """The demo's last step on a real board: flash it, stream the seed's moves, plot."""

    def step(model: ArmModel, out: Path, report: Report) -> str:

        fw = build_firmware(model, "uno")
        flash_port(fw.hex, port)
        telemetry = TelemetryLog.for_model(model)
        link = BoardLink.open(port, model, model.source, telemetry=telemetry)
        q0 = start_pose(model)
        q1 = joint_target(model, q0)
        moves = [("the joint move", q0, q1), ("back", q1, q0)]
        done = []
        try:
            link.handshake()
            link.prepare()
            for name, a, b in moves:
                move = plan_move(model, a, b, profile="trapezoid")
                stream_move(link, fixed_pieces(model, move.trajectory))
                done.append(name)
        finally:
            link.close()
        csv = out / "telemetry.csv"
        telemetry.to_csv(csv)

        names, cols = read_telemetry_csv(csv)
        plot_telemetry(names, cols, out / "telemetry.png", f"{model.name} at {port}")
        report.section(f"On the board at {port}")
        report.add(f"Flashed `{fw.hex}` and streamed: {', '.join(done)}.", "",
                   "![](telemetry.png)")
        return f"flashed and streamed {len(done)} moves on {port}"

    return step


STEPS: list[tuple[str, Step]] = [
    ("seed figures", step_seed_figures),
    ("plan the seed's moves", step_profiles),
    ("joint- vs task-space paths", step_paths),
    ("closed-loop simulation", step_closed_loop),
    ("loop analysis", step_analysis),
    ("generate and build the firmware", step_firmware),
    ("native equivalence", step_native_equivalence),
    ("emulated Uno: flash, stream, plant at the pins", step_emulated_board),
]


def run_demo(model: ArmModel, out: Path, quiet: bool = False, port: str | None = None) -> Path:
    """Run every step, printing progress to stderr; returns the report's path.

    With ``port`` the last step runs on the real board there instead of the emulated Uno.
    """
    steps = list(STEPS)
    if port is not None:
        steps[-1] = (f"board at {port}: flash, stream", real_board_step(port))
    out.mkdir(parents=True, exist_ok=True)
    report = Report(f"armloop demo: {model.name}")
    report.add("", f"Model `{model.source}`, hash `{model.model_hash()[:16]}`, "
               f"{model.n} joints, control at {model.control.rate_hz:g} Hz.")
    t_start = time.perf_counter()
    for i, (title, step) in enumerate(steps, 1):
        if not quiet:
            print(f"[{i}/{len(steps)}] {title} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        result = step(model, out, report)
        if not quiet:
            print(f"      {result}  ({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    report.add("", f"_Finished in {time.perf_counter() - t_start:.1f} s._")
    return report.write(out / "report.md")
