"""Closed-loop scenarios on the emulated Uno, each compared with the Python prediction.

A scenario runs the model's firmware against the plant at the pins
(:func:`armloop.hil.cosim.cosimulate`) and the same loop in Python
(:func:`armloop.hil.prediction.predict`)
with the firmware's own tick timing, then compares them tick by tick: the counts the
firmware read (must agree within one count at every tick), the duty it wrote, and, for
moves, its state and setpoint every tick (read back from its UART). Moves reach the
board through the test link hook ``firmware/test/runtime_probe.c`` (the pieces in flash,
fed into the queue between ticks, START once the queue is full), so the runtime, the
generated control step and the HAL are the product's; the hold runs the product firmware.

Streamed scenarios run the product firmware end to end (:mod:`armloop.hil.session`): the host
streamer over the emulated board's UART pty (handshake, pieces, START, heartbeats), the
prediction fed the tick inputs the rig read from the firmware's RAM at every tick start:
``stream-seed-move``, ``stream-task-line``, ``stream-link-pulled`` (the cable pulled
mid-move: decelerate, hold with gravity feedforward, fault LINK_LOSS), ``stream-underrun``
(only the first half of the move streamed, without LAST: fault UNDERRUN) and
``stream-blocked-release``.

Wiring faults (docs/safety.md, "Wiring faults on the emulated board"; not run by default):
``wiring-blocked`` (the first joint blocked half-way into the move: TRACKING's stop, then
STUCK where the stop outlasts the stuck time), ``wiring-dead-encoder`` (its encoder
unplugged half-way: the same at the board, while the blind joint is driven on),
``wiring-reversed`` (its motor leads swapped: RUNAWAY at the boot hold) and
``stream-wiring-dead-encoder`` (unplugged in the boot hold, then the move streamed:
nothing shows until the setpoint leaves); the judge checks the fault, its joint
and tick against the drive watch's rules and bounds (:mod:`armloop.hil.wiring`).

Probe scenarios (:data:`SCENARIOS`): ``boot-hold`` (power-up at the start pose under
gravity: hold within the arm's band), ``seed-move`` (the joint move: the first joint 60 %
of the way to its farther limit, the seed's 90° shoulder trapezoid on the seed arm),
``task-line`` (the approach and the straight tip line of :func:`armloop.hil.moves.task_line`),
``blocked-release`` (the first joint blocked a quarter into the move, shorter than the
drive watch's times, then released: no fault, and the arm reaches the target; a longer
block is ``wiring-blocked``), ``underrun`` (the queue runs dry half-way through the move:
decelerate at a_max, hold, fault UNDERRUN) and ``stop`` (STOP half-way: decelerate and
hold, no fault).

Every scenario is a template made the arm's own by :func:`for_arm` (times, bands, the
block, the pulled cable and the expected drive fault from :mod:`armloop.hil.arm_timing`);
:func:`plan_scenarios` sets aside, with the reason, what an arm cannot run before anything
is built (docs/hil.md, "Scenarios derived from the arm").
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.firmware_build import build_firmware
from armloop.codegen.monitor import RUNAWAY_TICKS, monitor
from armloop.codegen.pieces_fixed import FixedPiece
from armloop.codegen.quantize import quantize
from armloop.codegen.runtime_ref import (
    FAULT,
    FAULT_NONE,
    LINK_LOSS,
    RUN,
    RUNAWAY,
    STOPPING,
    STUCK,
    TRACKING,
    UNDERRUN,
)
from armloop.hil.arm_timing import (
    MIN_SETTLE_TICKS,
    ArmCannotSettle,
    ArmTiming,
    arm_timing,
    hold_band_counts,
    require_followable,
    require_holdable,
)
from armloop.hil.cosim import CosimResult, cosimulate, firmware_counts, sensor_values
from armloop.hil.moves import MoveUnavailable, joint_move, seed_move, start_pose, task_line
from armloop.hil.prediction import ProbeDriver, predict
from armloop.hil.runtime_sim import build_probe, parse_probe
from armloop.hil.session import StreamMove, predict_session, run_session
from armloop.hil.simavr_rig import F_CPU
from armloop.hil.wiring import Wiring, runaway_bound, tracking_stop_bound
from armloop.host.link.streamer import fixed_pieces
from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import Block
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import write_text_atomic
from armloop.host.model.plotting import pyplot, save_atomic
from armloop.host.model.trajectory.pieces import PiecewisePolynomial

HOLD_COUNTS = 2  # the boot hold must stay within this many counts once settled
PROBE_START_TICKS = 2  # the probe starts the move at tick 1 (the boot hold is tick 0)
#: the drive watch's faults (docs/safety.md), judged by :func:`_judge_drive_fault`
DRIVE_FAULTS = (TRACKING, STUCK, RUNAWAY)


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run. Times in s (``block``: (joints, start, end) from power-up);
    ``truncate``: keep the pieces that start before this fraction of the move and
    drop the LAST flag (an underrun); ``stop_at``: STOP this long after the move starts;
    ``wiring``: faults in the cables to the arm (:class:`armloop.hil.wiring.Wiring`; a hold
    with wiring faults runs on the probe build, whose trace gives the fault and its joint);
    ``expect_fault_joint``: the joint a drive-watch fault must name."""

    name: str
    description: str
    seconds: float
    move: Callable[[ArmModel], PiecewisePolynomial] | None = None
    truncate: float | None = None
    stop_at: float | None = None
    block: tuple[tuple[int, ...], float, float] | None = None
    expect_fault: int = FAULT_NONE
    stream: str | None = None  # streamed through the link: "full", "partial" or "pull"
    expect_error: str | None = None  # the streamer's error type, if it must raise one
    wiring: Wiring | None = None
    expect_fault_joint: int | None = None
    #: the arm's own scenario from this template (:func:`for_arm`); None: already concrete
    derive: Callable[[Scenario, ArmModel, ArmTiming], Scenario] | None = None
    pull_after_s: float = 0.8  # "pull": emulated s after the tick that took START
    block_from_start: bool = False  # ``block`` times count from the streamed START
    boot_s: float = 0.0  # streamed: emulated s of boot hold before the host opens the port


class ScenarioSkipped(ArmloopError):
    """The scenario cannot be run on this arm; the message says why."""


def for_arm(model: ArmModel, sc: Scenario) -> Scenario:
    """The scenario as it runs on ``model``: a template's times, block, stop and expected
    fault derived from the arm (:mod:`armloop.hil.arm_timing`); :class:`ScenarioSkipped`
    with the reason where the arm cannot run it. A scenario given its own ``seconds`` is
    run as given."""
    if sc.derive is None or sc.seconds:
        return sc
    try:
        require_holdable(model, start_pose(model), "at its start pose")
        if sc.move is not None:
            try:
                traj = sc.move(model)
            except MoveUnavailable as exc:
                raise ScenarioSkipped(str(exc)) from None
            require_followable(model, traj, f"the {sc.move.__name__.replace('_', ' ')}")
        return replace(sc.derive(sc, model, arm_timing(model)), derive=None)
    except ArmCannotSettle as exc:
        raise ScenarioSkipped(str(exc)) from None


def settled_band(model: ArmModel) -> np.ndarray:
    """Counts each settled joint stays within: :data:`HOLD_COUNTS` (a count of quantisation
    at the pins, one of the firmware's) plus the whole counts of
    :func:`~armloop.hil.arm_timing.hold_band_counts` (the drive's duty step)."""
    return np.array([HOLD_COUNTS + math.floor(hold_band_counts(model, j))
                     for j in range(model.n)], dtype=np.int64)


def _settle(m: ArmModel) -> float:
    """The arm's settling time (s; :mod:`armloop.hil.arm_timing`); 0 where its loop never
    settles (a scenario given its own length on such an arm is judged from power-up)."""
    t = arm_timing(m).settle_s
    return t if math.isfinite(t) else 0.0


def _line_move(m: ArmModel) -> PiecewisePolynomial:
    try:
        return task_line(m)
    except MoveUnavailable as exc:
        raise ScenarioSkipped(str(exc)) from None


def _hold(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    return replace(sc, seconds=2 * t.settle_s)


def _move(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    return replace(sc, seconds=PROBE_START_TICKS * m.control.dt + t.move_s + t.settle_s)


def _line(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    return replace(sc, seconds=PROBE_START_TICKS * m.control.dt
                   + _line_move(m).duration + t.settle_s)


def _block_window(m: ArmModel, t: ArmTiming) -> tuple[float, float]:
    """The block (start from the move's start, length; s); :class:`ScenarioSkipped` when it
    is shorter than a tick, or when the model's own closed loop of the blocked move leaves
    the drive watch's bound on any joint (the others are dragged by the coupling)."""
    if t.block_s < m.control.dt:
        raise ScenarioSkipped(
            f"the drive watch leaves no block of a tick: the first joint's setpoint leaves "
            f"its following-error bound within {t.block_s * 2 * 1000:.1f} ms at the joint "
            f"move's peak speed (TRACKING would start at once)")
    try:
        require_followable(m, joint_move(m), "the joint move with the first joint blocked",
                           Block((0,), t.block_start_s, t.block_start_s + t.block_s))
    except ArmCannotSettle as exc:
        raise ScenarioSkipped(str(exc)) from None
    return t.block_start_s, t.block_s


def _blocked(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    a, d = _block_window(m, t)
    t0 = PROBE_START_TICKS * m.control.dt
    return replace(sc, block=((0,), t0 + a, t0 + a + d),
                   seconds=t0 + t.move_s + d + 2 * t.settle_s)


def _underrun(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    return replace(sc, seconds=PROBE_START_TICKS * m.control.dt + t.move_s + t.stop_s
                   + t.settle_s)


def _stop(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    return replace(sc, stop_at=t.stop_at_s,
                   seconds=PROBE_START_TICKS * m.control.dt + t.stop_at_s + t.stop_s
                   + t.settle_s)


def _stream_settle(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    if sc.move is task_line:
        _line_move(m)
    return replace(sc, seconds=t.settle_s)


def _stream_braked(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    """A streamed move the board brakes (a pulled cable, an underrun): the settle after
    the streamer returns covers the brake and the loop's settling."""
    t.require_settling(m)
    return replace(sc, seconds=t.stop_s + t.settle_s, pull_after_s=t.pull_after_s)


def _stream_blocked(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    t.require_settling(m)
    a, d = _block_window(m, t)
    return replace(sc, block=((0,), a, a + d), block_from_start=True,
                   seconds=d + 2 * t.settle_s)


def _drive_fault(m: ArmModel, t: ArmTiming) -> tuple[int, float]:
    """The fault a joint blocked (or blind) mid-move latches, and the stuck time (s): STUCK
    when TRACKING's controlled stop lasts twice the stuck time, TRACKING when the stop and
    the tracking time together end within it; in between the order is not the model's to
    say and :class:`ScenarioSkipped` says so."""
    mon = monitor(m, quantize(m))[0]
    rate = m.control.rate_hz
    stuck_s, track_s = mon.stuck_ticks / rate, mon.track_ticks / rate
    if t.stop_s >= 2 * stuck_s:
        return STUCK, stuck_s
    if t.stop_s + track_s <= stuck_s:
        return TRACKING, stuck_s
    raise ScenarioSkipped(f"the tracking stop ({t.stop_s:.3f} s) and the stuck time "
                          f"({stuck_s:.3f} s) are too close to say which fault latches first")


def _wiring_mid_move(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    """A wiring fault half-way into the joint move. TRACKING's controlled stop brakes from
    the move's speed at a_max: when the brake outlasts the stuck time twice over the
    blocked joint is STUCK first, else TRACKING latches (:func:`_drive_fault`)."""
    fault, stuck_s = _drive_fault(m, t)
    t_mid = PROBE_START_TICKS * m.control.dt + t.move_s / 2
    kw: dict[str, Any] = ({"block": ((0,), t_mid, math.inf)} if sc.block is not None
                          else {"wiring": Wiring(dead_encoder=(0,), dead_at=t_mid)})
    return replace(sc, seconds=t_mid + t.stop_s + 2 * stuck_s + 0.1, expect_fault=fault, **kw)


def _wiring_boot(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    """A reversed motor at power-up: RUNAWAY within the watch's excursion bound
    (:func:`armloop.hil.wiring.runaway_bound`); the run lasts four times what that excursion
    takes at the bound's peak acceleration (the drive pushes with less), then the stuck
    time."""
    mon = monitor(m, quantize(m))[0]
    b = runaway_bound(m, 0)
    return replace(sc, seconds=4 * math.sqrt(2 * b.excursion / b.accel)
                   + mon.stuck_ticks / m.control.rate_hz)


def _stream_wiring(sc: Scenario, m: ArmModel, t: ArmTiming) -> Scenario:
    """An encoder dead in the boot hold once it has settled (the arm's settling time: the
    frozen reading's constant duty then holds the arm, where in the power-up transient the
    blind joint drifts on for as long as the host takes to START), before the host opens
    the port: STUCK once the streamed move leaves the frozen reading (the stop outlasts the
    stuck time) or TRACKING."""
    t.require_settling(m)
    fault, stuck_s = _drive_fault(m, t)
    dead_at = t.settle_s
    return replace(sc, seconds=t.stop_s + 2 * stuck_s, expect_fault=fault,
                   wiring=replace(sc.wiring, dead_at=dead_at),
                   boot_s=dead_at + MIN_SETTLE_TICKS * m.control.dt)


SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("boot-hold", "power up at the start pose (full gravity load) and hold with "
             "gravity feedforward", 0.0, derive=_hold),
    Scenario("seed-move", "the joint move (the first joint 60 % of the way to its farther "
             "limit; the seed's 90° shoulder trapezoid), then rest", 0.0, joint_move,
             derive=_move),
    Scenario("task-line", "to the line's first pose, then the straight tip line to its "
             "second (the seed: (30°, 45°) to (−30°, 45°))", 0.0, task_line, derive=_line),
    Scenario("blocked-release", "the joint move with the first joint blocked a quarter into "
             "the move, for half the drive watch's shorter time, then released: no fault, "
             "the integral recovers and the arm reaches the target", 0.0, joint_move,
             derive=_blocked),
    Scenario("underrun", "the joint move with the queue running dry half-way: decelerate, "
             "hold, fault UNDERRUN", 0.0, joint_move, truncate=0.5, expect_fault=UNDERRUN,
             derive=_underrun),
    Scenario("stop", "STOP half-way into the joint move: decelerate at a_max and hold", 0.0,
             joint_move, derive=_stop),
    Scenario("stream-seed-move", "the joint move streamed by the host to the product "
             "firmware", 0.0, joint_move, stream="full", derive=_stream_settle),
    Scenario("stream-task-line", "to the line's first pose, then the straight tip line, "
             "streamed", 0.0, task_line, stream="full", derive=_stream_settle),
    Scenario("stream-link-pulled", "the joint move streamed through a cable pulled 40 % of "
             "the move after START: decelerate, hold with gravity feedforward, fault "
             "LINK_LOSS", 0.0, joint_move, stream="pull", expect_fault=LINK_LOSS,
             expect_error="LinkLostError", derive=_stream_braked),
    Scenario("stream-underrun", "only the first half of the joint move streamed (no LAST): "
             "decelerate, hold, fault UNDERRUN", 0.0, joint_move, truncate=0.5,
             stream="partial", expect_fault=UNDERRUN, expect_error="BoardFaultError",
             derive=_stream_braked),
    Scenario("stream-blocked-release", "the joint move streamed with the first joint blocked "
             "a quarter into the move (from START), then released", 0.0, joint_move,
             stream="full", derive=_stream_blocked),
    # wiring faults (docs/safety.md, "Wiring faults on the emulated board")
    Scenario("wiring-blocked", "the joint move with the first joint blocked from half-way on "
             "(an obstacle that stays): TRACKING begins a controlled stop; when the stop "
             "outlasts the stuck time STUCK latches and the joint's drive is cut, else "
             "TRACKING", 0.0, joint_move, block=((0,), 0.0, math.inf), expect_fault=STUCK,
             expect_fault_joint=0, derive=_wiring_mid_move),
    Scenario("wiring-dead-encoder", "the joint move with the first joint's encoder unplugged "
             "half-way: the board sees what a blocked joint shows (TRACKING's stop, then "
             "STUCK when the stop outlasts the stuck time) while the blind joint is driven on",
             0.0, joint_move, wiring=Wiring(dead_encoder=(0,), dead_at=0.0),
             expect_fault=STUCK, expect_fault_joint=0, derive=_wiring_mid_move),
    Scenario("wiring-reversed", "power up with the first joint's motor leads swapped: the "
             "boot hold's gravity feedforward pushes it the wrong way, RUNAWAY cuts its "
             "drive; the limp joint then falls under gravity", 0.0,
             wiring=Wiring(reversed_motor=(0,)), expect_fault=RUNAWAY, expect_fault_joint=0,
             derive=_wiring_boot),
    Scenario("stream-wiring-dead-encoder", "the joint move streamed to the product firmware "
             "with the first joint's encoder unplugged in the boot hold (once it has settled, "
             "before the host opens the port): nothing shows until the move leaves "
             "the frozen reading, then TRACKING's stop and STUCK", 0.0, joint_move,
             stream="full", wiring=Wiring(dead_encoder=(0,)), expect_fault=STUCK,
             expect_fault_joint=0, expect_error="BoardFaultError", derive=_stream_wiring),
)}
#: The scenarios ``armloop hil --target simavr`` runs by default: the product path where it
#: covers the probe's (the probe keeps STOP mid-move).
DEFAULT_SCENARIOS = ("boot-hold", "stream-seed-move", "stream-task-line", "stream-link-pulled",
                     "stream-underrun", "stream-blocked-release", "stop")


# ----------------------------------------------------------------------------- results


@dataclass
class ScenarioResult:
    """An emulated run, its prediction and their tick-by-tick comparison."""

    scenario: Scenario
    model: ArmModel
    emulated: CosimResult
    predicted: CosimResult
    wiring_notes: list[str]
    firmware: dict[str, Any]
    move_start_tick: int | None
    checks: dict[str, bool] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)
    predict_seconds: float = 0.0
    session: Any = None  # armloop.hil.session.SessionResult of a streamed scenario

    @property
    def passed(self) -> bool:
        return all(self.checks.values())

    def summary(self) -> dict[str, Any]:
        e = self.emulated
        return {
            "scenario": self.scenario.name,
            "description": self.scenario.description,
            "verdict": "PASS" if self.passed else "FAIL",
            "checks": dict(self.checks),
            "figures": dict(self.figures),
            "ticks": int(len(e.tick_duty)),
            "emulated_s": round(e.emulated_seconds, 4),
            "wall_s": round(e.wall_seconds, 3),
            "predict_wall_s": round(self.predict_seconds, 3),
            "speed": round(e.speed, 3),
            "tick_cycles": _tick_figures(e),
            "firmware": self.firmware,
            "wiring_notes": list(self.wiring_notes),
            "metrics": e.metrics_dict(),
        }


def _tick_figures(e: CosimResult) -> dict[str, Any]:
    t = (e.report.tick if e.report is not None else {}) or {}
    keys = ("period", "worst_cycles", "mean_cycles", "budget_share", "jitter_pp",
            "latency_min", "latency_max", "skipped_periods")
    return {k: t.get(k) for k in keys}


def compare(emulated: CosimResult, predicted: CosimResult) -> dict[str, Any]:
    """Tick-by-tick differences: counts (max |Δ| per joint), duty, states and setpoints."""
    n = min(len(emulated.tick_counts), len(predicted.tick_counts))
    dc = np.abs(emulated.tick_counts[:n] - predicted.tick_counts[:n])
    dd = np.abs(emulated.tick_duty[:n] - predicted.tick_duty[:n])
    out: dict[str, Any] = {
        "ticks_compared": n,
        "max_count_diff": int(dc.max()) if n else 0,
        "max_duty_diff": int(dd.max()) if n else 0,
        "ticks_duty_differs": int(np.count_nonzero(dd.any(axis=1))) if n else 0,
    }
    if emulated.tick_state and predicted.tick_state:
        m = min(n, len(emulated.tick_state))
        out["state_mismatches"] = sum(a != b for a, b in zip(
            emulated.tick_state[:m], predicted.tick_state[:m], strict=True))
    if emulated.tick_setpoint_q8 is not None and predicted.tick_setpoint_q8 is not None:
        m = min(n, len(emulated.tick_setpoint_q8))
        out["max_setpoint_diff_q8"] = int(np.abs(
            emulated.tick_setpoint_q8[:m] - predicted.tick_setpoint_q8[:m]).max()) if m else 0
    return out


# ----------------------------------------------------------------------------- the runner


def _pieces(model: ArmModel, traj: PiecewisePolynomial, truncate: float | None
            ) -> list[FixedPiece]:
    """The move as the host streams it (each joint in its own counts, no piece shorter
    than the board's queue needs), cut at ``truncate``."""
    pieces = fixed_pieces(model, traj)
    if truncate is not None:
        total = sum(p.ticks for p in pieces)
        pieces = [p for p in pieces if p.start_tick < truncate * total]
    return pieces


def _probe_trace(path: Path, n: int) -> tuple[list[str], np.ndarray, Any]:

    rec = parse_probe(path.read_bytes(), n)
    states = [s for _, s, _, _ in rec.trace]
    sp = np.array([list(s) for _, _, _, s in rec.trace], dtype=np.int64).reshape(-1, n)
    return states, sp, rec.status


def run_scenario(model: ArmModel, scenario: Scenario | str, board: str = "uno",
                 seconds: float | None = None) -> ScenarioResult:
    """Run one scenario on the emulated ``board`` and against its prediction.

    ``seconds`` overrides the scenario's length (0 in a scenario: the move plus 1 s).
    """

    sc = for_arm(model, SCENARIOS[scenario] if isinstance(scenario, str) else scenario)
    if sc.stream is not None:
        return run_streamed(model, sc, board, seconds)
    m, notes = model, []
    rate = m.control.rate_hz
    traj = sc.move(m) if sc.move is not None else None
    length = seconds if seconds is not None else sc.seconds
    if length <= 0:
        length = (traj.duration if traj is not None else 0.0) + _settle(m)
    ticks = max(2, round(length * rate))
    q0 = start_pose(m)
    pieces: list[FixedPiece] = []
    with tempfile.TemporaryDirectory(prefix="armloop-cosim-") as tmp:
        log = Path(tmp) / "uart.bin"
        if traj is None and sc.wiring is None:
            fw = build_firmware(m, board)
            uart = None
        elif traj is None:
            fw = build_probe(m, ticks, None, trace=True, board=board)
            uart = log
        else:
            pieces = _pieces(m, traj, sc.truncate)
            defines = {}
            if sc.truncate is not None:
                defines["PROBE_NO_LAST"] = 1
            if sc.stop_at is not None:
                # the probe starts the move at tick 2 (the boot hold is tick 1)
                defines["PROBE_STOP_AT"] = 1 + round(sc.stop_at * rate)
            fw = build_probe(m, ticks, pieces, trace=True, board=board, defines=defines)
            uart = log
        block = None if sc.block is None else Block(tuple(sc.block[0]), *sc.block[1:])
        emulated = cosimulate(m, fw.elf, ticks if uart is None else ticks + 10, board=board,
                              q0=q0, uart_log=uart, block=block, wiring=sc.wiring)
        if uart is not None:
            states, sp, status = _probe_trace(uart, m.n)
            emulated.tick_state = states
            emulated.tick_setpoint_q8 = sp
            emulated.status.update({"state": status.state, "fault": status.fault,
                                    "fault_joint": status.fault_joint,
                                    "q_meas": list(status.q_meas), "duty": list(status.duty),
                                    "overruns": status.overruns,
                                    "encoder_errors": status.encoder_errors})
    driver = ProbeDriver(pieces, fw.queue_depth, last=sc.truncate is None,
                         stop_at=None if sc.stop_at is None else 1 + round(sc.stop_at * rate))
    t_pred = time.perf_counter()
    predicted = predict(m, len(emulated.tick_duty), emulated.first_tick_cycle,
                        emulated.tick_delay, driver if pieces else None, q0=q0,
                        block=block, wiring=sc.wiring, board=board)
    predict_s = time.perf_counter() - t_pred
    start = (predicted.tick_state.index("RUN") if "RUN" in predicted.tick_state else None)
    res = ScenarioResult(sc, m, emulated, predicted, notes, fw.as_dict(), start,
                         predict_seconds=predict_s)
    _metrics_reference(res, traj)
    _judge(res)
    return res


def run_streamed(model: ArmModel, sc: Scenario, board: str = "uno",
                 settle: float | None = None, flash: bool = False) -> ScenarioResult:
    """A streamed scenario (:func:`armloop.hil.session.run_session`): the product firmware, the host
    streamer over the pty, the plant at the pins; ``settle`` (s) after the move overrides
    the scenario's ``seconds``."""

    sc = for_arm(model, sc)
    assert sc.move is not None and sc.stream is not None
    traj = sc.move(model)
    mv = StreamMove(sc.name, traj, sc.stream, fraction=sc.truncate or 1.0,
                    pull_after_s=sc.pull_after_s)
    block = None if sc.block is None else Block(tuple(sc.block[0]), *sc.block[1:])
    s = run_session(model, [mv], board=board, flash=flash, block=block, wiring=sc.wiring,
                    settle_s=sc.seconds if settle is None else settle,
                    q0=start_pose(model), block_from_start=sc.block_from_start,
                    boot_s=sc.boot_s)
    t_pred = time.perf_counter()
    predicted, drv = predict_session(s)
    predict_s = time.perf_counter() - t_pred
    starts = s.start_ticks
    res = ScenarioResult(sc, model, s.emulated, predicted, [], s.firmware,
                         starts[0] if starts else None, predict_seconds=predict_s)
    res.session = s
    _metrics_reference(res, traj)
    _judge(res)
    out = s.moves[0] if s.moves else None
    res.checks["prediction_fed_the_same_inputs"] = not drv.mismatches
    res.checks["streamer_outcome"] = out is not None and out.error_type == sc.expect_error
    res.checks["expected_fault"] = s.emulated.status["fault"] == sc.expect_fault
    res.checks["ends_holding"] = s.emulated.status["state"] == (
        "FAULT" if sc.expect_fault else "HOLD")
    res.figures["start_tick"] = res.move_start_tick
    res.figures["streamer"] = (out.error_type or "ok") if out is not None else None
    if out is not None and out.error and out.error_type != sc.expect_error:
        res.figures["streamer_error"] = out.error
    res.figures["retransmissions"] = (out.result or {}).get("stats", {}).get(
        "retransmissions") if out is not None else None
    res.figures["telemetry_rows"] = len(s.telemetry)
    return res


def _metrics_reference(res: ScenarioResult, traj: PiecewisePolynomial | None) -> None:
    """Desired path and target of both results: the move from its first RUN tick."""
    for r in (res.emulated, res.predicted):
        if traj is None or res.move_start_tick is None:
            continue
        t0 = r.tick_t[res.move_start_tick]
        s = traj.sample(np.clip(r.t - t0, 0.0, traj.duration))
        r.q_des = np.where((r.t >= t0)[:, None], s.q, r.q0)
        r.target = traj.sample(traj.duration).q[0]
        r.reference_end = float(t0 + traj.duration)
        if (res.scenario.truncate is not None or res.scenario.stop_at is not None
                or res.scenario.expect_fault):
            r.target = res.predicted.tick_setpoint_q8[-1] / 256.0 / np.array(
                [j.encoder.counts / (2 * math.pi) for j in r.model.joints])


def _judge(res: ScenarioResult) -> None:
    e, p, sc = res.emulated, res.predicted, res.scenario
    cmp = compare(e, p)
    res.figures.update(cmp)
    res.checks["runs_to_the_end"] = len(e.tick_duty) >= len(p.tick_duty) > 0
    res.checks["within_one_count_every_tick"] = cmp["max_count_diff"] <= 1
    if "state_mismatches" in cmp:
        res.checks["same_state_every_tick"] = cmp["state_mismatches"] == 0
    if "max_setpoint_diff_q8" in cmp:
        res.checks["same_setpoints_every_tick"] = cmp["max_setpoint_diff_q8"] == 0
    st = e.status
    if "q_meas" in st:
        # the count the firmware reports is the count the rig generated for its last tick
        res.checks["firmware_reads_the_rig_counts"] = (
            list(st["q_meas"]) == [int(v) for v in e.tick_counts[-1]])
        res.checks["no_overruns"] = st["overruns"] == 0 and st["encoder_errors"] == 0
        res.checks["expected_fault"] = st["fault"] == sc.expect_fault
        res.checks["ends_holding"] = st["state"] == ("FAULT" if sc.expect_fault else "HOLD")
    if e.report is not None:
        res.figures["overruns_span"] = e.report.tick.get("skipped_periods")
    rate = res.model.control.rate_hz
    settled = int(_settle(res.model) * rate)
    c = e.tick_counts
    if sc.expect_fault in DRIVE_FAULTS:
        # the arm is not at a pose of its own choosing: the watch's rules are judged instead
        _judge_drive_fault(res)
    elif sc.move is None:
        # the boot hold holds the pose it read at power-up
        dev = int(np.abs(c[settled:] - c[0]).max()) if len(c) > settled else 0
        band = settled_band(res.model)
        devs = (np.abs(c[settled:] - c[0]).max(axis=0) if len(c) > settled
                else np.zeros(res.model.n, dtype=np.int64))
        res.figures["settle_s"] = round(settled / rate, 4)
        res.figures["hold_max_counts_after_settle"] = dev
        res.figures["hold_max_counts"] = int(np.abs(c - c[0]).max())
        res.figures["hold_band_counts"] = band.tolist()
        res.checks["holds_within_its_band"] = bool(np.all(devs <= band))
    else:
        m = res.model
        tgt = np.array(firmware_counts(m, sensor_values(m, quantize(m), e.target, e.q0)))
        last = c[-max(1, MIN_SETTLE_TICKS):]
        mets = e.metrics()
        band = settled_band(m)
        res.figures["final_error_counts"] = (last[-1] - tgt).tolist()
        res.figures["final_spread_counts"] = int(np.ptp(last, axis=0).max())
        res.figures["end_band_counts"] = band.tolist()
        res.checks["at_rest_at_the_end"] = bool(np.all(np.ptp(last, axis=0) <= band))
        res.checks["reaches_its_end_pose"] = bool(np.all(
            np.abs(last[-1] - tgt) <= band + HOLD_COUNTS))
        res.figures["peak_error_deg"] = [round(math.degrees(x.peak_error), 3) for x in mets]
        res.figures["overshoot_deg"] = [round(math.degrees(x.overshoot), 3) for x in mets]
        res.figures["settling_time_s"] = [None if math.isinf(x.settling_time)
                                          else round(x.settling_time, 3) for x in mets]
        res.figures["peak_duty"] = np.abs(e.tick_duty).max(axis=0).tolist()


def _first(states: list[str], name: str, start: int = 0) -> int | None:
    return next((k for k in range(start, len(states)) if states[k] == name), None)


def fault_start(sc: Scenario) -> float:
    """When a scenario's wiring fault begins (s from power-up): the block, the encoder going
    dead, else power-up (a reversed motor)."""
    if sc.block is not None:
        return float(sc.block[1])
    if sc.wiring is not None and sc.wiring.dead_encoder:
        return float(sc.wiring.dead_at)
    return 0.0


def _judge_drive_fault(res: ScenarioResult) -> None:
    """A drive-watch fault against the watch's rules (docs/safety.md, "Wiring faults on the
    emulated board"), from the emulated board's own trace (its counts, setpoints and states)
    and the reference's torque (the duties equal the firmware's every tick):

    * the fault names the expected joint, at the tick the prediction latches it;
    * RUNAWAY on the RUNAWAY_TICKS-th tick, from the first beyond the error bound, whose
      count moved against a torque of at least a quarter of the limit (no tick moving with
      it between), and the joint's true excursion until its cut takes effect within
      :func:`armloop.hil.wiring.runaway_bound`;
    * TRACKING's stop (RUN to STOPPING) on the ``track_ticks``-th tick in a row beyond the
      bound, no later than :func:`armloop.hil.wiring.tracking_stop_bound` after the joint
      stopped following;
    * STUCK on the ``stuck_ticks``-th tick in a row at the torque limit without a count of
      motion;
    * after STUCK or RUNAWAY a ``limp`` joint's drive is cut from the next tick on.
    """
    e, p, sc, model = res.emulated, res.predicted, res.scenario, res.model
    j = sc.expect_fault_joint
    n_e, n_p = len(e.tick_state), len(p.tick_state)
    k_f, k_fp = _first(e.tick_state, FAULT), _first(p.tick_state, FAULT)
    res.figures["fault_tick"] = k_f
    res.figures["fault_tick_predicted"] = k_fp
    if "fault_joint" in e.status:  # the probe's report (a streamed run's RAM watch has none)
        res.checks["expected_fault_joint"] = e.status["fault_joint"] == j
    res.checks["same_fault_tick"] = k_f is not None and k_f == k_fp
    # a streamed run reports its states, not its setpoints: the reference's then
    setpoints = e.tick_setpoint_q8 if e.tick_setpoint_q8 is not None else p.tick_setpoint_q8
    if j is None or k_f is None or setpoints is None or p.tick_torque is None:
        res.checks["watch_rule_as_derived"] = False
        return
    mon = monitor(model, quantize(model))[j]
    dt = model.control.dt
    cpr = model.joints[j].encoder.counts / (2 * math.pi)
    n = min(n_e, n_p, len(e.tick_counts))
    c = e.tick_counts[:n, j].astype(np.int64)
    err = setpoints[:n, j].astype(np.int64) - (c << 8)
    beyond = np.abs(err) > mon.error_q8
    tq = p.tick_torque[:n, j].astype(np.int64)
    t0 = fault_start(sc)
    res.figures["fault_after_s"] = round(float(e.tick_t[k_f] - t0), 4)
    rules = []
    code = e.status.get("fault")
    if code == RUNAWAY:
        run, k_r = 0, None
        for k in range(1, k_f + 1):
            pushing = (err[k] > 0 and tq[k] >= mon.push) or (err[k] < 0 and tq[k] <= -mon.push)
            dq = int(c[k] - c[k - 1])
            if not (beyond[k] and pushing):
                run = 0
            elif (dq < 0) if err[k] > 0 else (dq > 0):
                run += 1
                if run >= RUNAWAY_TICKS:
                    k_r = k
                    break
            elif dq != 0:
                run = 0
        first = int(np.argmax(beyond)) if beyond.any() else None
        res.figures["error_beyond_bound_tick"] = first
        rules.append(k_r == k_f)
        if k_f + 1 < n:
            t_cut = e.tick_t[k_f + 1] + e.tick_delay[k_f + 1] / F_CPU
            i = int(np.searchsorted(e.t, t_cut, side="right"))
            exc = float(np.abs(e.q[:i, j] - e.q[0, j]).max())
            bound = runaway_bound(model, j)
            res.figures["runaway_excursion_deg"] = round(math.degrees(exc), 3)
            res.figures["runaway_bound_deg"] = round(math.degrees(bound.excursion), 3)
            res.checks["runaway_excursion_within_bound"] = exc <= bound.excursion
    k_t = _first(e.tick_state[:n], STOPPING)
    if k_t is not None and k_t > 0 and e.tick_state[k_t - 1] == RUN:
        k_e = k_t
        while k_e > 0 and beyond[k_e - 1]:
            k_e -= 1
        res.figures["tracking_stop_tick"] = k_t
        rules.append(bool(beyond[k_t]) and k_t - k_e + 1 == mon.track_ticks)
        k0 = int(np.searchsorted(e.tick_t[:n], t0))
        sp = setpoints[:n, j] / 256.0
        k_move = max(1, k0)
        while k_move < k_t and sp[k_move] == sp[k_move - 1]:
            k_move += 1
        if k_move > k0:
            # the fault came in a hold: nothing to see until the setpoint leaves
            res.figures["silent_ticks"] = k_move - k0
            if res.session is not None:  # the fault each tick found, from the RAM watch
                quiet = all(x.fault == FAULT_NONE for x in res.session.inputs[k0:k_move + 1])
            else:
                quiet = all(st_ in ("HOLD", RUN) for st_ in e.tick_state[k0:k_move])
            res.checks["no_fault_until_the_setpoint_moves"] = quiet
        elif 0 < k0 < k_t:
            steps = np.diff(sp[k0 - 1:k_t + 1])
            direction = 1.0 if steps.sum() >= 0 else -1.0
            speed = float(np.min(np.abs(steps))) * cpr ** -1 / dt
            e0 = direction * float(err[k0 - 1]) / 256.0 / cpr
            if speed > 0:
                bound_s = tracking_stop_bound(mon.error_q8 / 256.0 / cpr, e0, speed,
                                              mon.track_ticks, dt)
                res.figures["tracking_stop_after_s"] = round(float(e.tick_t[k_t] - t0), 4)
                res.figures["tracking_stop_bound_s"] = round(bound_s, 4)
                res.checks["tracking_stop_within_bound"] = bool(
                    e.tick_t[k_t] - t0 <= bound_s + 1e-9)
    if code == STUCK:
        k1 = k_f - mon.stuck_ticks + 1
        at_limit = np.abs(tq) >= mon.torque_limit
        rules.append(k1 >= 1 and bool(at_limit[k1:k_f + 1].all()) and not at_limit[k1 - 1]
                     and int(np.abs(c[k1:k_f + 1] - c[k1]).max()) <= 1)
        res.figures["stuck_saturated_from_tick"] = k1
    if code in (STUCK, RUNAWAY) and mon.limp and k_f + 1 < n:
        res.checks["drive_cut_after_the_fault"] = bool(np.all(e.tick_duty[k_f + 1:, j] == 0))
    if sc.wiring is not None and sc.wiring.dead_encoder and j in sc.wiring.dead_encoder:
        i0 = int(np.searchsorted(e.t, t0))
        res.figures["blind_travel_deg"] = round(math.degrees(float(
            np.abs(e.q[i0:, j] - e.q[i0, j]).max())), 2)
    res.checks["watch_rule_as_derived"] = bool(rules) and all(rules)


def plan_scenarios(model: ArmModel, names: list[str] | None = None
                   ) -> tuple[list[Scenario], dict[str, str]]:
    """The scenarios (default :data:`DEFAULT_SCENARIOS`) as they run on ``model``, and
    those it cannot run with the reason (name -> reason); nothing is built yet."""
    names = list(DEFAULT_SCENARIOS) if names is None else names
    unknown = [n for n in names if n not in SCENARIOS]
    if unknown:
        raise ArmloopError(f"unknown scenario {unknown[0]!r}; known: {', '.join(SCENARIOS)}")
    runnable, skipped = [], {}
    for n in names:
        try:
            runnable.append(for_arm(model, SCENARIOS[n]))
        except ScenarioSkipped as exc:
            skipped[n] = str(exc)
    return runnable, skipped


def run_all(model: ArmModel, names: list[str] | None = None, board: str = "uno"
            ) -> tuple[list[ScenarioResult], dict[str, str]]:
    """Every scenario (or those named), in order, and those skipped with the reason."""
    runnable, skipped = plan_scenarios(model, names)
    return [run_scenario(model, sc, board) for sc in runnable], skipped


__all__ = [
    "DEFAULT_SCENARIOS",
    "SCENARIOS",
    "Scenario",
    "ScenarioResult",
    "compare",
    "ScenarioSkipped",
    "fault_start",
    "for_arm",
    "plan_scenarios",
    "run_all",
    "run_scenario",
    "run_streamed",
    "seed_move",
    "task_line",
    "write_report",
]


# ----------------------------------------------------------------------------- report


def _plot(res: ScenarioResult, path: Path) -> None:

    plt = pyplot()

    e, p = res.emulated, res.predicted
    n = res.model.n
    fig, ax = plt.subplots(3, n, figsize=(5.5 * n, 8.5), sharex=True, squeeze=False)
    for j, name in enumerate(res.model.joint_names):
        a = ax[0][j]
        a.plot(e.t, np.degrees(e.q_des[:, j]), "k:", lw=1, label="desired")
        a.plot(e.t, np.degrees(e.q[:, j]), lw=1.6, label="emulated (firmware on simavr)")
        a.plot(p.t, np.degrees(p.q[:, j]), "--", lw=1, label="predicted (Python)")
        a.set_ylabel(f"{name} angle (deg)")
        a.legend(fontsize=7)
        a.set_title(f"{res.scenario.name}: {name}")
        b = ax[1][j]
        b.plot(e.t, np.degrees(e.q_des[:, j] - e.q[:, j]), lw=1, label="emulated")
        b.plot(p.t, np.degrees(p.q_des[:, j] - p.q[:, j]), "--", lw=1, label="predicted")
        b.set_ylabel("tracking error (deg)")
        b.legend(fontsize=7)
        c = ax[2][j]
        c.step(e.tick_t, e.tick_duty[:, j], where="post", lw=1, label="emulated duty")
        m = min(len(e.tick_duty), len(p.tick_duty))
        c.step(e.tick_t[:m], e.tick_counts[:m, j] - p.tick_counts[:m, j], where="post",
               lw=1, label="count difference (emulated − predicted)")
        c.set_ylabel("duty (of ±255) / counts")
        c.set_xlabel("time from power-up (s)")
        c.legend(fontsize=7)
    fig.tight_layout()
    save_atomic(fig, path, dpi=90)


def write_report(results: list[ScenarioResult], out_dir: str | Path,
                 skipped: dict[str, str] | None = None) -> Path:
    """``report.md`` and one PNG per scenario in ``out_dir`` (``skipped``: scenario -> why
    it was not run); the Markdown path."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ArmloopError(f"cannot create report folder {out}: {exc.strerror}") from None
    if not results:
        raise ArmloopError("no scenario results to report")
    model = results[0].model
    lines = [f"# Closed loop on the emulated Uno: {model.name}", "",
             f"Model hash `{model.model_hash()}`. Each scenario runs the firmware on simavr "
             "(ATmega328P, 16 MHz) with the plant co-simulated at its pins, and the same loop "
             "in Python (the runtime's integer reference, the same plant, the firmware's tick "
             "timing); they must agree within one encoder count at every tick.", ""]
    for note in results[0].wiring_notes:
        lines.append(f"* Wiring for the rig: {note}.")
    lines += ["", "| scenario | verdict | ticks | max Δcount | max Δduty | emulated s | wall s "
              "| emulated s / wall s | worst tick cycles | jitter (cycles p-p) |",
              "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        s = r.summary()
        tc = s["tick_cycles"]
        lines.append(f"| {s['scenario']} | **{s['verdict']}** | {s['ticks']} | "
                     f"{s['figures']['max_count_diff']} | {s['figures']['max_duty_diff']} | "
                     f"{s['emulated_s']:.2f} | {s['wall_s'] + s['predict_wall_s']:.1f} | "
                     f"{s['speed']:.2f} | {tc['worst_cycles']} of {tc['period']} | "
                     f"{tc['jitter_pp']} |")
    for name, why in (skipped or {}).items():
        lines.append(f"| {name} | skipped: {why} | | | | | | | | |")
    lines += ["", "Flash and RAM of the builds (bytes):", "",
              "| scenario | firmware | flash | of | static RAM | of |",
              "|---|---|---:|---:|---:|---:|"]
    for r in results:
        f = r.firmware
        kind = ("product" if (r.scenario.move is None and r.scenario.wiring is None)
                or r.scenario.stream else "runtime + probe link hook")
        lines.append(f"| {r.scenario.name} | {kind} | {f['flash_bytes']} | {f['flash_budget']} "
                     f"| {f['ram_bytes']} | {f['ram_budget']} |")
    for r in results:
        s = r.summary()
        png = out / f"{r.scenario.name}.png"
        _plot(r, png)
        lines += ["", f"## {r.scenario.name}: {s['verdict']}", "", r.scenario.description + ".",
                  "", "| check | |", "|---|---|"]
        lines += [f"| {k.replace('_', ' ')} | {'yes' if v else '**no**'} |"
                  for k, v in s["checks"].items()]
        lines += ["", "| figure | value |", "|---|---|"]
        lines += [f"| {k.replace('_', ' ')} | {v} |" for k, v in s["figures"].items()]
        lines += ["", f"![{r.scenario.name}]({png.name})"]
    return write_text_atomic(out / "report.md", "\n".join(lines) + "\n")
