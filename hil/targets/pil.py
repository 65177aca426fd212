"""Processor in the loop: the control step of the product firmware, through the link.

:class:`PilControl` sends control-step vectors as ``PIL_STEP`` frames over a
:class:`armloop.host.link.session.BoardLink` (pyserial, or any port it takes) to a board running
the product firmware, keeps up to ``window`` steps in flight (at most the protocol's
window of 8), and collects each ``PIL_RESULT``. Three places run that firmware
(:func:`open_pil`): the native board program on a pty (``native-board``), the real ELF on
the emulated Uno (``simavr``, free-running) and a real board on a serial port
(``serial``).

State. A PIL step runs on a controller state of the board's own, which the host cannot
write: it can only reset it (``armloop_control_reset`` on the step's ``q_meas``, bit 16
of the control word, docs/protocol.md). So every sequence of vectors starts with a
reset step and its reference starts from the reset state; integrals, filtered
derivatives and anti-windup are reached by running the sequence long enough (the
"windup" sequences and the closed-loop moves of :func:`pil_vectors`). A sequence is
self-contained, so a step whose result frame was lost (its ACK arrived) is recovered by
running its whole sequence again. The state itself is not observable over the link: a
state that differs shows in the outputs of the following steps.

Only the control step crosses the link. ``armloop_gravity`` is checked through it: a
HOLD step with gravity feed-forward only returns g(q_des) as its ``ff`` outputs;
``armloop_control_reset`` runs at every sequence start, seen in the outputs after it.
``armloop_torque_to_duty`` and ``armloop_control_enable`` have no PIL path; the native
tier checks them.

The vector layout is 4n + 1 inputs and 3n outputs, so PIL reaches arms of at most
3 joints (:func:`pil_supported`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from armloop.codegen import protocol as P
from armloop.codegen.firmware_build import build_firmware, load_board, wired_board
from armloop.codegen.intref import (
    FF_DYNAMICS,
    FF_GRAVITY,
    MODE_HOLD,
    MODE_TRACK,
    IntegerController,
    accel_from_si,
    counts_from_rad,
    error_budgets,
    gravity_batch,
    q8_from_rad,
    velocity_from_si,
)
from armloop.codegen.quantize import Formats, quantize
from armloop.hil.simavr_rig import EMULATED_LINK_TIMEOUT_S, RigOptions, SimavrRig
from armloop.hil.targets.native_board import NativeBoard
from armloop.hil.targets.native_control import (
    ControlBatch,
    ControlVectors,
    control_vectors,
    reference_control,
)
from armloop.host.link.errors import LinkError
from armloop.host.link.messages import (
    WINDOW,
    AckStatus,
    ClearFault,
    Limp,
    PilResult,
    PilStep,
    State,
    TelemetryRate,
)
from armloop.host.link.session import POLL_S, BoardLink
from armloop.host.model.arm import ArmModel
from armloop.host.model.closed_loop import simulate
from armloop.host.model.dynamics import gravity_torque
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.planner import plan_move

#: Control word: bits 0-7 mode, 8-15 feed-forward flags, bit 16 reset the PIL state first.
PIL_RESET = P.CONSTANTS_BY_NAME["PIL_RESET"]
#: Inputs and outputs a PIL_STEP / PIL_RESULT frame can carry.
MAX_INPUTS = P.message("PIL_STEP").max_items
MAX_OUTPUTS = P.message("PIL_RESULT").max_items
TARGETS = ("native-board", "simavr", "serial")
#: Steps per sequence of the random and edge vectors (the first is the reset).
SEQUENCE_STEPS = 16
WINDUP_STEPS = 160
RERUNS = 8
#: The board's UART receive ring (firmware/src/link/uart.h): more PIL steps in flight than
#: fit in it (beside the one being decoded) overflow it while the board's answers, which
#: are longer than the steps, hold it back; the losses then cost retransmissions.
UART_RX_SIZE = 64
#: Plant steps per control tick in the closed-loop moves (coarser than the model's own
#: step: the vectors need realistic encoder samples, not the finest dynamics).
PLANT_STEPS_PER_TICK = 10


class PilError(ArmloopError):
    """PIL cannot run: too many joints, the board refused a step, results were lost."""


def pil_supported(n_joints: int) -> bool:
    """Whether an arm of ``n_joints`` fits the PIL vector layout (4n + 1 in, 3n out)."""
    return 4 * n_joints + 1 <= MAX_INPUTS and 3 * n_joints <= MAX_OUTPUTS


def uart_window(n_joints: int) -> int:
    """PIL steps in flight to a board behind a UART: 1 + the steps that fit in its ring."""
    wire = 1 + 4 * (4 * n_joints + 1) + 8  # payload + header, CRC, COBS and delimiter
    return max(1, min(WINDOW, 1 + UART_RX_SIZE // wire))


def require_supported(model: ArmModel) -> None:
    if not pil_supported(model.n):
        raise PilError(
            f"{model.name} has {model.n} joints, but a PIL_STEP frame carries 4n + 1 inputs "
            f"and 3n outputs, so PIL reaches arms of at most 3 joints; the native tier "
            f"(armloop hil --target native) checks the {model.n}-joint step bit for bit")


# ----------------------------------------------------------------------------- vectors


@dataclass
class PilVectors:
    """Groups of sequences (each a :class:`ControlVectors` whose state0 is the reset state
    of its first row), by kind: ``random``, ``edge``, ``windup``, ``trajectory``."""

    groups: list[tuple[str, ControlVectors]]

    @property
    def calls(self) -> int:
        return sum(v.calls for _, v in self.groups)

    def kinds(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for kind, v in self.groups:
            out[kind] = out.get(kind, 0) + v.calls
        return out


def reset_state(q_first: np.ndarray, n: int) -> np.ndarray:
    """``armloop_control_reset`` on each sequence's first q_meas: (v, 3n) int64."""
    v = q_first.shape[0]
    return np.concatenate([np.zeros((v, 2 * n), np.int64), q_first.astype(np.int64)], axis=1)


def _with_reset_state(vec: ControlVectors, n: int) -> ControlVectors:
    first = vec.q_meas.reshape(-1, vec.steps, n)[:, 0, :]
    return replace(vec, state0=reset_state(first, n))


def _error_for_torque(jf, torque: int) -> int:
    """The largest error (counts Q8, within the clamp) whose P term is at most ``torque``."""
    lo, hi = 0, jf.e_max
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if jf.kp.apply(mid) <= torque:
            lo = mid
        else:
            hi = mid - 1
    return lo


def windup_vectors(model: ArmModel, sequences: int, seed: int = 1,
                   steps: int = WINDUP_STEPS) -> ControlVectors:
    """A constant error for 3/4 of a sequence, then the opposite one (TRACK, full
    feed-forward). The error's P term is a fraction of the torque limit (0.2 to 1.2 by
    sequence), so the integral winds up: to ``±i_limit`` where the torque leaves room, into
    the anti-windup stop where it does not; then it unwinds across the sign change."""
    f = quantize(model)
    n = f.n
    rng = np.random.default_rng(seed + 101)
    e_sat = np.array([_error_for_torque(j, j.torque_limit) for j in f.joints], np.int64)
    cpr = np.array([j.counts_per_rad for j in f.joints])
    lo, hi = np.floor(model.q_min * cpr), np.ceil(model.q_max * cpr)
    rows = sequences * steps
    q0 = rng.integers(lo.astype(np.int64), hi.astype(np.int64) + 1, size=(sequences, n))
    q_meas = np.repeat(q0, steps, axis=0) + rng.integers(-2, 3, size=(rows, n))
    sgn = rng.choice([-1, 1], size=(sequences, n))
    frac = np.array([0.2, 0.4, 0.6, 1.2])[np.arange(sequences) % 4]
    k = np.arange(steps)[None, :, None]
    sign = np.where(k < (3 * steps) // 4, 1, -1) * sgn[:, None, :]
    size = np.minimum(np.round(frac[:, None] * e_sat[None, :]), [j.e_max for j in f.joints])
    q_des = q_meas * 256 + (sign * size[:, None, :].astype(np.int64)).reshape(rows, n)
    zeros = np.zeros((rows, n), np.int64)
    mode = np.full(rows, MODE_TRACK)
    ff = np.full(rows, FF_GRAVITY | FF_DYNAMICS)
    vec = ControlVectors(steps, np.zeros((sequences, 3 * n), np.int64), q_meas, q_des,
                         zeros, zeros.copy(), mode, ff)
    return _with_reset_state(vec, n)


_TRAJECTORY_CACHE: dict[tuple[str, int, float, int], list[ControlVectors]] = {}


def trajectory_vectors(model: ArmModel, moves: int = 2, settle_s: float = 0.2,
                       seed: int = 1) -> list[ControlVectors]:
    """Closed-loop planned moves: each a sequence whose inputs are the ticks of a planned
    trapezoid move (q_des, qd_des, qdd_des) and whose q_meas are the simulated arm's
    encoder samples under the integer controller (``armloop.host.model.closed_loop``), one
    reset first.
    Moves alternate between 20 % and 80 % of each joint's range (and back). Cached per
    model hash: the closed loop takes about a second per move."""
    key = (model.model_hash(), moves, settle_s, seed)
    if key not in _TRAJECTORY_CACHE:
        _TRAJECTORY_CACHE[key] = _trajectory_vectors(model, moves, settle_s, seed)
    return _TRAJECTORY_CACHE[key]


def _trajectory_vectors(model: ArmModel, moves: int, settle_s: float,
                        seed: int) -> list[ControlVectors]:

    f = quantize(model)
    n = f.n
    rng = np.random.default_rng(seed + 202)
    span = model.q_max - model.q_min
    a = model.q_min + 0.2 * span
    b = model.q_min + 0.8 * span
    out = []
    for m in range(moves):
        jitter = rng.uniform(-0.05, 0.05, n) * span
        q_from, q_to = (a, b + jitter) if m % 2 == 0 else (b, a + jitter)
        q_to = np.clip(q_to, model.q_min, model.q_max)
        mv = plan_move(model, q_from, q_to, profile="trapezoid")
        ctrl = IntegerController(model, f)
        res = simulate(model, mv.trajectory, mv.duration + settle_s, controller=ctrl,
                       step=model.control.dt / PLANT_STEPS_PER_TICK)
        t = res.tick_t
        s = mv.trajectory.sample(np.minimum(t, mv.duration))
        js = f.joints
        q_meas = np.array([[counts_from_rad(jf, q) for jf, q in zip(js, row, strict=True)]
                           for row in res.tick_meas], dtype=np.int64)
        q_des = np.array([[q8_from_rad(jf, q) for jf, q in zip(js, row, strict=True)]
                          for row in s.q], dtype=np.int64)
        qd = np.array([[velocity_from_si(f, jf, v) for jf, v in zip(js, row, strict=True)]
                       for row in s.qd], dtype=np.int64)
        qdd = np.array([[accel_from_si(f, jf, v) for jf, v in zip(js, row, strict=True)]
                        for row in s.qdd], dtype=np.int64)
        rows = len(t)
        vec = ControlVectors(rows, np.zeros((1, 3 * n), np.int64), q_meas, q_des, qd, qdd,
                             np.full(rows, MODE_TRACK), np.full(rows, FF_GRAVITY | FF_DYNAMICS))
        out.append(_with_reset_state(vec, n))
    return out


def pil_vectors(model: ArmModel, vectors: int, seed: int = 1,
                trajectory_moves: int = 2) -> PilVectors:
    """About ``vectors`` control-step calls for PIL: ``trajectory_moves`` closed-loop planned
    moves, an eighth in windup sequences, the rest random and edge sequences of
    :data:`SEQUENCE_STEPS` (:func:`armloop.hil.targets.native_control.control_vectors`, a
    quarter of them edge cases) — every sequence from the reset state."""
    require_supported(model)
    n = model.n
    groups: list[tuple[str, ControlVectors]] = []
    left = vectors
    for vec in trajectory_vectors(model, trajectory_moves, seed=seed) if trajectory_moves else []:
        groups.append(("trajectory", vec))
        left -= vec.calls
    wind = max(4, vectors // (8 * WINDUP_STEPS))
    groups.append(("windup", windup_vectors(model, wind, seed)))
    left -= wind * WINDUP_STEPS
    seqs = max(4, -(-max(left, 0) // SEQUENCE_STEPS))
    vec = _with_reset_state(control_vectors(model, seqs, seed, steps=SEQUENCE_STEPS), n)
    m = seqs // 4  # control_vectors puts its edge cases in the first quarter

    def part(v: ControlVectors, s0: int, s1: int) -> ControlVectors:
        r0, r1 = s0 * v.steps, s1 * v.steps
        return ControlVectors(v.steps, v.state0[s0:s1], v.q_meas[r0:r1], v.q_des[r0:r1],
                              v.qd_des[r0:r1], v.qdd_des[r0:r1], v.mode[r0:r1], v.ff[r0:r1])

    if m:
        groups.append(("edge", part(vec, 0, m)))
    groups.append(("random", part(vec, m, seqs)))
    return PilVectors(groups)


def frame_inputs(vec: ControlVectors, n: int) -> np.ndarray:
    """The PIL_STEP inputs of each row, (rows, 4n + 1) int64: q_meas, q_des, qd_des, qdd_des,
    control word (reset flag on each sequence's first row)."""
    rows = vec.calls
    word = (np.asarray(vec.mode, np.int64) & 0xFF) | ((np.asarray(vec.ff, np.int64) & 0xFF) << 8)
    word[::vec.steps] |= PIL_RESET
    ins = np.concatenate([np.asarray(a, np.int64).reshape(rows, n)
                          for a in (vec.q_meas, vec.q_des, vec.qd_des, vec.qdd_des)], axis=1)
    # the control word is an unsigned u32 on the board; the frame carries it as i32
    return np.concatenate([ins, word[:, None]], axis=1)


# ----------------------------------------------------------------------------- the target


@dataclass
class PilStats:
    """What a PIL run cost: steps, wall time, reruns, the board's cycle counts."""

    steps: int = 0
    seconds: float = 0.0
    reruns: int = 0
    cycles_max: int = 0
    cycles_sum: int = 0
    duplicate_results: int = 0
    link: dict[str, Any] = field(default_factory=dict)

    @property
    def per_second(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"steps": self.steps, "seconds": round(self.seconds, 3),
                "vectors_per_s": round(self.per_second, 1), "reruns": self.reruns,
                "cycles_max": self.cycles_max,
                "cycles_mean": round(self.cycles_sum / self.steps, 1) if self.steps else 0,
                "duplicate_results": self.duplicate_results, "link": self.link}


class PilControl:
    """The product firmware's control step over a :class:`BoardLink`, as a control target.

    On :meth:`start` the board is put in ``LIMP`` (PIL runs only there: torque is cut)
    and its telemetry switched off (more of the line for results); :meth:`close`
    restores the telemetry and, if the board was holding before, holds the measured pose
    again (``CLEAR_FAULT`` from ``LIMP``). ``window``: PIL steps in flight, 1..8.
    """

    def __init__(self, link: BoardLink, model: ArmModel, name: str = "serial",
                 window: int = WINDOW, restore_hold: bool = True) -> None:
        require_supported(model)
        if not 1 <= window <= WINDOW:
            raise PilError(f"the PIL window must be 1..{WINDOW}, got {window}")
        self.link = link
        self.model = model
        self.n = model.n
        self.name = name
        self.window = window
        self.restore_hold = restore_hold
        self.stats = PilStats()
        self._was_holding = False
        self._stack = contextlib.ExitStack()

    # -- session ------------------------------------------------------------------------

    def _send_wait(self, msg, what: str, timeout: float = 2.0) -> None:
        n = self.link.send_sequenced(msg, what)
        self.link.wait_acked(n, timeout)

    def start(self, timeout: float = 3.0) -> PilControl:
        link = self.link
        seen = link.status_count
        link.wait_for(lambda: link.status_count > seen, timeout)  # the state after boot
        self._was_holding = link.state == State.HOLD and not link.fault
        if link.state != State.LIMP:
            self._send_wait(Limp(), "LIMP (PIL runs with the torque cut)")
            if not link.wait_for(lambda: link.state == State.LIMP, timeout):
                raise PilError(f"the board on {link.port_name} did not go LIMP for PIL "
                               f"(state {link.state_name()})")
        self._send_wait(TelemetryRate(0, 0), "TELEMETRY_RATE off")
        return self

    def close(self) -> None:
        """Restore telemetry (and the hold), close the link and whatever runs the board."""
        try:
            if self.link.banner is not None:
                self._send_wait(self.link.telemetry_rate(), "TELEMETRY_RATE")
                if self.restore_hold and self._was_holding:
                    self._send_wait(ClearFault(0), "CLEAR_FAULT (hold the measured pose)")
        except (LinkError, ArmloopError):
            pass
        finally:
            self.link.close()
            self._stack.close()

    def __enter__(self) -> PilControl:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- steps --------------------------------------------------------------------------

    def run(self, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run each row of ``inputs`` ((rows, 4n + 1), in order) as one PIL step; the
        outputs (rows, 3n) int64 and the board's cycle counts (rows,). Rows whose result
        frame was lost are run again with their sequence (from the previous reset row up
        to the last lost row; the rows had before must repeat exactly); :class:`PilError`
        if results are still lost after :data:`RERUNS` reruns."""
        inputs = np.asarray(inputs, dtype=np.int64)
        rows = inputs.shape[0]
        if inputs.ndim != 2 or inputs.shape[1] != 4 * self.n + 1:
            raise PilError(f"PIL inputs must be (rows, {4 * self.n + 1}), got {inputs.shape}")
        if rows and not inputs[0, -1] & PIL_RESET:
            raise PilError("the first PIL step must reset the PIL state (bit 16)")
        out = np.zeros((rows, 3 * self.n), np.int64)
        cycles = np.zeros(rows, np.int64)
        have = np.zeros(rows, bool)
        t0 = time.perf_counter()
        todo = np.arange(rows)
        for attempt in range(RERUNS + 1):
            self._run_rows(inputs, todo, out, cycles, have)
            missing = np.flatnonzero(~have)
            if not missing.size:
                break
            if attempt == RERUNS:
                raise PilError(f"{missing.size} PIL results were lost on "
                               f"{self.link.port_name} {RERUNS + 1} times over")
            starts = np.flatnonzero(inputs[:, -1] & PIL_RESET)
            first = np.unique(starts[np.searchsorted(starts, missing, side="right") - 1])
            last = np.maximum.reduceat(missing, np.searchsorted(missing, first))
            ends = last + 1
            todo = np.concatenate([np.arange(a, b) for a, b in zip(first, ends, strict=True)])
            self.stats.reruns += todo.size
        self.stats.seconds += time.perf_counter() - t0
        self.stats.steps += rows
        self.stats.cycles_max = max(self.stats.cycles_max, int(cycles.max(initial=0)))
        self.stats.cycles_sum += int(cycles.sum())
        self.stats.link = self.link.stats.as_dict(self.link.decoder)
        return out, cycles

    def _run_rows(self, inputs: np.ndarray, todo: np.ndarray, out: np.ndarray,
                  cycles: np.ndarray, have: np.ndarray) -> None:
        """Run rows ``todo`` in order; fill ``out``/``cycles`` where ``have`` is False and
        set it. A row already had (a rerun of its sequence) must come out the same."""
        link = self.link
        inflight: dict[int, int] = {}  # unwrapped sequence number -> row
        got: dict[int, bool] = {}
        width = 3 * self.n

        def on_message(msg) -> None:
            if not isinstance(msg, PilResult):
                return
            n = next((k for k in inflight if k % 65536 == msg.seq), None)
            if n is None:
                self.stats.duplicate_results += 1  # a resent result of an ACKed step
                return
            row = inflight[n]
            if len(msg.outputs) != width:
                raise PilError(f"PIL_RESULT with {len(msg.outputs)} outputs, expected {width}")
            if got.get(row):
                self.stats.duplicate_results += 1
                if tuple(out[row]) != msg.outputs:
                    raise PilError(f"the board answered step seq {msg.seq} twice, differently")
                return
            got[row] = True
            if have[row]:
                if tuple(out[row]) != msg.outputs:
                    raise PilError(f"a rerun of PIL step {row} gave other outputs: the "
                                   f"board's PIL state is not what the reset made it")
                return
            out[row] = msg.outputs
            cycles[row] = msg.cycles
            have[row] = True

        def on_acked(e) -> None:
            inflight.pop(e.n, None)

        old = link.on_message, link.on_acked
        link.on_message, link.on_acked = on_message, on_acked
        try:
            rows = [inputs[r].tolist() for r in todo]
            i = 0
            while i < len(rows) or inflight:
                while i < len(rows) and len(inflight) < self.window and link.can_send(False):
                    n = link.send_sequenced(PilStep(tuple(rows[i])), "PIL_STEP")
                    inflight[n] = int(todo[i])
                    i += 1
                link.poll(POLL_S)
        except LinkError as exc:
            if getattr(exc, "status", None) == AckStatus.BAD_STATE:
                raise PilError(f"{exc}: PIL_STEP runs only while the board is LIMP") from None
            raise
        finally:
            link.on_message, link.on_acked = old

    # -- the ControlTarget calls that PIL reaches ---------------------------------------

    def control(self, state0, q_meas, q_des, qd_des, qdd_des, mode, ff,
                steps: int) -> ControlBatch:
        """Sequences of ``steps`` calls, each from the reset state of its first q_meas
        (the only state PIL can set: :class:`PilError` otherwise). The returned ``state`` is
        empty: the board's PIL state is not observable over the link."""
        n = self.n
        vec = ControlVectors(steps, np.asarray(state0, np.int64), np.asarray(q_meas),
                             np.asarray(q_des), np.asarray(qd_des), np.asarray(qdd_des),
                             np.asarray(mode), np.asarray(ff))
        first = vec.q_meas.reshape(-1, steps, n)[:, 0, :]
        if not np.array_equal(vec.state0, reset_state(first, n)):
            raise PilError("PIL can only start a sequence from the reset state "
                           "(integral 0, derivative 0, previous = the first q_meas)")
        res, _ = self.run(frame_inputs(vec, n))
        return ControlBatch(res[:, :n], res[:, n:2 * n], res[:, 2 * n:],
                            np.zeros((vec.state0.shape[0], 0), np.int64))

    def gravity(self, q) -> np.ndarray:
        """g(q) through the step: one reset HOLD step per pose with gravity feed-forward
        only, whose ``ff`` outputs are ``armloop_gravity(q_des)``."""
        q = np.asarray(q, dtype=np.int64)
        rows, n = q.shape
        q_meas = q >> 8
        zeros = np.zeros((rows, n), np.int64)
        vec = ControlVectors(1, reset_state(q_meas, n), q_meas, q, zeros, zeros,
                             np.full(rows, MODE_HOLD), np.full(rows, FF_GRAVITY))
        res, _ = self.run(frame_inputs(vec, n))
        return res[:, 2 * n:]


# ----------------------------------------------------------------------------- opening


def _native_board(model: ArmModel, board: str, stack: contextlib.ExitStack) -> str:

    return stack.enter_context(NativeBoard(model, board=board)).port


def _simavr(model: ArmModel, board: str, stack: contextlib.ExitStack) -> str:

    fw = build_firmware(model, board)
    rig = SimavrRig(fw.elf, options=RigOptions(mcu=load_board(board).mcu, hold=True,
                                               reset_on_open=True))
    return stack.enter_context(rig).pty


def open_pil(model: ArmModel, target: str, port: str | None = None,
             window: int | None = None, model_name: str = "the model",
             board: str | None = None) -> PilControl:
    """Start ``target`` (``native-board``, ``simavr``) or open ``port`` (``serial``),
    handshake (the banner must match ``model``), go LIMP: a started :class:`PilControl`.
    ``board``: the board the firmware is built for (default: the one the arm's pins are
    wired for, :func:`armloop.codegen.firmware_build.wired_board`).
    ``window`` defaults to the protocol's 8 for the native board (a pty, no UART ring) and
    :func:`uart_window` for the others. Close it (or use ``with``) to stop what was started."""
    require_supported(model)
    if target not in TARGETS:
        raise PilError(f"unknown PIL target {target!r}: one of {', '.join(TARGETS)}")
    board = board or wired_board(model)
    stack = contextlib.ExitStack()
    try:
        if target == "native-board":
            port = _native_board(model, board, stack)
        elif target == "simavr":
            port = _simavr(model, board, stack)
        elif not port:
            raise PilError("the serial target needs a port (--port)")
        extra = {}
        if target == "simavr":

            extra["link_timeout"] = EMULATED_LINK_TIMEOUT_S
        link = BoardLink.open(port, model, model_name, **extra)
        if window is None:
            window = WINDOW if target == "native-board" else uart_window(model.n)
        pil = PilControl(link, model, target, window)
        pil._stack = stack
        return pil.start()
    except BaseException:
        stack.close()
        raise


@contextlib.contextmanager
def pil_target(model: ArmModel, target: str, port: str | None = None,
               window: int | None = None, board: str | None = None) -> Iterator[PilControl]:
    """:func:`open_pil` as a context manager."""
    pil = open_pil(model, target, port, window, board=board)
    try:
        yield pil
    finally:
        pil.close()


# ----------------------------------------------------------------------------- check


def check_pil(target: PilControl, model: ArmModel, vectors: int = 4000, seed: int = 1,
              trajectory_moves: int = 2) -> dict[str, Any]:
    """Run about ``vectors`` control-step calls (:func:`pil_vectors`) and ``vectors // 8``
    gravity poses through ``target`` and compare each output with the integer reference.

    Returns ``functions`` (per generated function: ``vectors``, ``mismatches``; a
    control-step vector mismatches if any of its 3n outputs differs), ``kinds`` (vectors
    and mismatches per kind), ``mismatches`` and the run's ``stats``.
    """
    f: Formats = quantize(model)
    n = f.n
    pv = pil_vectors(model, vectors, seed, trajectory_moves)
    inputs = np.concatenate([frame_inputs(v, n) for _, v in pv.groups])
    refs = [reference_control(f, v) for _, v in pv.groups]
    want = np.concatenate([np.concatenate([r.duty, r.torque, r.ff], axis=1) for r in refs])
    got, _ = target.run(inputs)
    bad = (got != want).any(axis=1)
    kinds: dict[str, dict[str, int]] = {}
    row = 0
    for kind, v in pv.groups:
        k = kinds.setdefault(kind, {"vectors": 0, "mismatches": 0})
        k["vectors"] += v.calls
        k["mismatches"] += int(bad[row:row + v.calls].sum())
        row += v.calls
    functions = {"armloop_control_step": {"vectors": int(inputs.shape[0]),
                                          "mismatches": int(bad.sum())}}

    rng = np.random.default_rng(seed + 303)
    ng = max(1, vectors // 8)
    cpr = np.array([j.counts_per_rad for j in f.joints])
    q = np.round(rng.uniform(model.q_min - 1, model.q_max + 1, (ng, n)) * cpr * 256)
    half = np.array([1 << (j.bits + 7) for j in f.joints], dtype=np.int64)  # half turn, Q8
    edge = rng.random((ng, n)) < 0.2
    q = np.where(edge, rng.choice([-1, 1], (ng, n)) * half + rng.integers(-300, 301, (ng, n)),
                 q).astype(np.int64)
    g_got = target.gravity(q)
    g_bad = (g_got != gravity_batch(f, q)).any(axis=1)
    functions["armloop_gravity"] = {"vectors": ng, "mismatches": int(g_bad.sum())}
    total = sum(r["mismatches"] for r in functions.values())
    return {"functions": functions, "kinds": kinds, "mismatches": total,
            "float_budget": _gravity_float_budget(model, f, q[~edge.any(axis=1)],
                                                  g_got[~edge.any(axis=1)]),
            "stats": target.stats.as_dict(), "window": target.window,
            "not_over_pil": ["armloop_torque_to_duty", "armloop_control_enable"]}


def _gravity_float_budget(model: ArmModel, f: Formats, q_q8: np.ndarray,
                          g_lsb: np.ndarray) -> dict[str, Any]:
    """The target's gravity torques against the float reference
    (``armloop.host.model.dynamics``), with
    the budget derived from the formats (``armloop.codegen.intref.error_budgets``), N·m per
    joint."""

    budget = np.asarray(error_budgets(model, f)["gravity"], dtype=float)
    if q_q8.shape[0] == 0:
        return {"poses": 0, "within": True, "budget_nm": budget.tolist()}
    cpr = np.array([j.counts_per_rad for j in f.joints])
    g_float = gravity_torque(model, q_q8 / 256.0 / cpr)
    err = np.abs(g_lsb * f.torque_lsb - g_float).max(axis=0)
    return {"poses": int(q_q8.shape[0]), "max_error_nm": err.tolist(),
            "budget_nm": budget.tolist(), "within": bool(np.all(err <= budget))}


def rate_text(stats: dict[str, Any]) -> str:
    """One line: steps, wall time, steps per second, the board's worst step cycles."""
    cyc = stats.get("cycles_max", 0)
    link = stats.get("link", {})
    return (f"{stats['steps']} PIL steps in {stats['seconds']:.2f} s "
            f"({stats['vectors_per_s']:.0f} vectors/s, {link.get('retransmissions', 0)} "
            f"retransmissions" + (f", worst step {cyc} cycles" if cyc else "") + ")")
