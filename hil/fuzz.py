"""A board-level fuzz of the firmware's safety: random and adversarial inputs through the
real link, the board's every tick checked against the invariants it promises.

The board defends the arm (docs/safety.md): every loaded piece is checked against the
motion envelope, every setpoint and hold pose is clamped into the position limits, the
desired velocity into its bound, and a fault never cuts torque. This module feeds a board
what a careless or hostile host could send and checks, at every control tick, that the
promises hold.

**Inputs** (:class:`Fuzzer`, one seeded :class:`numpy.random.Generator`, so a seed is a
run): planned moves (the host planner's trapezoid, S-curve and quintic moves, quantized as
``armloop stream`` does), random pieces (random degrees, ticks and forward differences,
inside and beyond their widths and bounds, starts off the held pose, discontinuous
continuations, positions beyond the limits, huge velocities, malformed frames), pieces that
run at speed toward a limit until only the stop can save them (the longest piece the
envelope accepts there, found with the reference check, and one tick longer), ``STOP`` at
a random tick, ``ESTOP``, ``LIMP`` then ``CLEAR_FAULT``, ``CLEAR_FAULT`` of a latched
fault (and of the wrong one), a new ``HELLO`` in the middle of a move, link silence (the
board's watchdog), a slow host (ticks between the frames of one piece), blocked joints
(the native plant holds their count: the drive watch), and board resets: with the arm put
back at its power-up pose, or with it elsewhere (a quadrature joint counts from 0 wherever
it boots, so only "it holds where it is" is asserted there). Pieces are sent as raw
frames (:mod:`armloop.host.link.framing` and :mod:`armloop.host.link.messages`), never
through the streamer: the host's own pre-check (``require_within``) would refuse what the
board must refuse itself.

**Invariants** (:func:`check_ticks`, every tick of the board's own record):

* ``setpoint`` -- the commanded position ``q_des`` within the position limits (counts Q8,
  the runtime's clamp ``[ceil(q_min·cpr·256), floor(q_max·cpr·256)]``), in every state;
* ``hold`` -- the held pose within the same limits;
* ``velocity`` -- ``|qd_des|`` within :func:`armloop.codegen.envelope.velocity_limits`
  (``v_max·(1 + 1/16) + 1.5·a_max/rate``, the envelope's bound);
* ``torque`` / ``duty`` -- the commanded torque within the joint's ``torque_limit`` (its
  torque Q), the duty within ``±PWM_TOP``;
* ``plant`` -- the arm's position within the limits plus :attr:`Bounds.margin_q8` (derived
  there);
* ``no_limp`` -- the board is ``LIMP`` only after a ``LIMP`` it was sent;
* ``estop_holds`` -- after an ``ESTOP`` it holds the pose it commanded at that instant, in
  ``FAULT``, until told otherwise;
* ``clear_recovers`` -- an accepted ``CLEAR_FAULT`` (the cause gone) leaves the board in
  ``HOLD`` without a fault at the next tick;
* ``boot_holds`` -- after a reset the board holds the pose it measures (clamped), still;
* ``start_at_rest`` -- a run's first two setpoints differ by no more than a move's first
  piece may move (the envelope's at-rest rule); ``smooth`` -- while it runs or stops, the
  setpoints' second difference stays within the acceleration bound plus a piece
  boundary's continuity tolerances (:attr:`Bounds.smooth_q8`);
* ``encoder`` (emulated) -- the firmware reads the count the arm shows, less the count
  where it booted;
* ``answer`` -- the board's answer to every ``PIECE`` frame equals the host-side reference
  (:class:`Gate`: the link layer's slot rules and :func:`armloop.codegen.envelope.check_joint`),
  accepted and refused alike, status for status; natively also ``START``, ``LIMP`` and
  ``CLEAR_FAULT``.

**Where**: :class:`NativeTarget` runs the native board program built with ASan/UBSan
(``board_native --step``: ticks only when asked, so a seed gives the same run every time;
its ``--record`` file carries every tick); :class:`SimavrTarget` runs the real AVR ELF on
simavr with the plant (:class:`armloop.hil.cosim.PinPlant`) at its pins, the tick's values
read from the chip's RAM at every tick (``--watch``). :func:`run_fuzz` runs sequences and
returns a :class:`Report` (inputs tried per kind, answers, ticks, violations with the input
that caused each).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import select
import struct
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import serial

from armloop.codegen.envelope import Envelope, check_joint, velocity_limits
from armloop.codegen.firmware_build import (
    LIMIT_MARGIN_DEG,
    build_firmware,
    load_board,
    queue_depth,
)
from armloop.codegen.fixed import wrap
from armloop.codegen.monitor import monitor
from armloop.codegen.pieces_fixed import (
    FD_FRAC_BITS,
    MAX_DEGREE,
    MAX_PIECE_TICKS,
    FixedPiece,
    fd_diffs_over_ticks,
    fd_widths,
    motion_bounds,
    setpoint_q8,
)
from armloop.codegen.quantize import quantize
from armloop.hil.cosim import (
    PinPlant,
    firmware_counts,
    is_potentiometer,
    power_up_values,
    rig_values,
    start_rig,
)
from armloop.hil.prediction import RAM_WATCH, TickInputs
from armloop.hil.session import elf_symbols
from armloop.hil.targets.native_board import NativeBoard, record_dtype
from armloop.host.link.framing import FrameDecoder, Header, ProtocolError, encode_frame
from armloop.host.link.messages import (
    BAUD,
    LIMP_CONFIRM,
    PIECE_FLAG_LAST,
    PIECE_HEADER,
    PROTOCOL_VERSION,
    Ack,
    AckStatus,
    Banner,
    ClearFault,
    EStop,
    Fault,
    FaultCode,
    Hello,
    Limp,
    Message,
    MsgType,
    Nak,
    NakReason,
    Start,
    State,
    Stop,
    TelemetryRate,
    decode_message,
    joints_per_frame,
)
from armloop.host.link.streamer import fixed_pieces
from armloop.host.model.analysis import analyze
from armloop.host.model.arm import ArmModel, Pins, load_model
from armloop.host.model.dynamics import gravity_torque, mass_matrix
from armloop.host.model.errors import ArmloopError
from armloop.host.model.resources import example
from armloop.host.model.trajectory.sync import plan_for_model

#: The inputs, by kind, with their weights in a sequence (natively; the emulated plant
#: has no blocked joints).
KINDS: dict[str, float] = {
    "move": 4.0, "random": 4.0, "brake": 2.0, "stop": 1.0, "estop": 1.0, "limp": 1.0,
    "clear": 1.0, "silence": 1.0, "hello": 0.5, "block": 1.0, "reset_home": 0.5,
    "reset_elsewhere": 0.5, "malformed": 1.0,
}
#: The interrupts a move or a run of random pieces may get at a random tick.
INTERRUPTS = ("stop", "estop", "limp", "silence", "hello", "block", "reset_home",
              "reset_elsewhere")
REST = (State.HOLD, State.FAULT, State.LIMP)
#: ``NAK(QUEUE_FULL)`` as an answer (the ACK statuses are the protocol's).
QUEUE_FULL = -NakReason.QUEUE_FULL
_NO_HOLD = -(1 << 31)  # a record without the held pose (simavr)
#: RK4 steps of the emulated arm per control tick (the co-simulation's default is its
#: 0.1 ms step: 50 at 200 Hz): the board's behaviour is what is checked, and ten steps
#: still resolve the arm's fastest time constant (milliseconds) at 1 kHz and below.
PLANT_STEPS = 10


class FuzzError(ArmloopError):
    """The fuzz could not run (a target did not answer): not a safety violation."""


# ----------------------------------------------------------------------------- bounds


@dataclass(frozen=True)
class Bounds:
    """The invariants' bounds for one arm, per joint, in the board's units.

    ``lo8``/``hi8``: the setpoint clamp (counts Q8, ``armloop_runtime.h``'s
    ``RT_CLAMP_SETPOINTS``, :class:`armloop.codegen.runtime_ref.Runtime`'s ``clamp``);
    ``qd``: the desired-velocity clamp (:func:`velocity_limits`); ``torque``: the torque Q
    limit; ``pwm_top``; ``fault_lo``/``fault_hi``: the measured counts beyond which the
    board latches POSITION_LIMIT (the limits and 2°).

    ``margin_q8``: how far the arm may be past a limit (counts Q8). The board never
    commands a position beyond a limit (``setpoint``, checked exactly), but it accepts a
    state from which a stop at ``a_max`` ends up to ``slack8`` past the limit
    (codegen/envelope.py: two ticks of the velocity bound and an eighth of the
    deceleration, for the discrete stop's excess over a continuous one and a state
    extrapolated past an acceleration step): the clamp halts the setpoint at the limit,
    and an arm that brakes at ``a_max`` from the speed it has there runs on for that
    distance. On top of that comes its following error when the clamp engages, and the
    encoder's half count. Hence:

    * **native** (``plant="ideal"``): the board program's plant is the previous setpoint
      read back in whole counts (a blocked joint stays where it was, inside): it halts
      with the setpoint, no following error: margin **one count** (256);
    * **emulated** (``plant="physical"``, simavr with the plant at the pins): **one count
      plus the braking slack plus the following error**, ``256 + slack8 + error_q8``. The
      board bounds the following error only through its drive watch (TRACKING beyond
      ``error_q8`` = ``torque_limit / (2 kp)``, 8 counts .. 10°, for ``tracking_time``), so
      ``error_q8`` is its honest bound. Seed arm: 1 + 7.0 + 113.8 counts (10.7°). This
      holds for an arm that can follow its setpoints (``fit``, :func:`fit_joints`): a
      drive that brakes the joint at ``a_max`` and a loop that is stable, with a phase
      margin of at least 20°, at the control rate. Where either fails the model is one
      the arm cannot do (the envelope's stop is not the arm's, or the arm oscillates about
      any setpoint), and the joint's position is reported (:attr:`Report.unfit`) rather
      than checked.

    ``fit`` also decides whether the drive watch must stay quiet (``healthy_watch``): on
    the physical arm as above; natively, whether the drive has torque enough for accepted
    motion (:func:`braking_drives`), since a feedforward at its limit with the joint still
    is what STUCK looks for.
    """

    lo8: tuple[int, ...]
    hi8: tuple[int, ...]
    qd: tuple[int, ...]
    torque: tuple[int, ...]
    pwm_top: int
    margin_q8: tuple[int, ...]
    error_q8: tuple[int, ...]
    slack8: tuple[int, ...]
    cpr: tuple[float, ...]
    rest_q8: tuple[int, ...]
    smooth_q8: tuple[int, ...]
    fit: tuple[bool, ...]
    fault_lo: tuple[int, ...]
    fault_hi: tuple[int, ...]
    ideal: bool = True

    @classmethod
    def of(cls, model: ArmModel, plant: str = "ideal") -> Bounds:
        f = quantize(model)
        lo, hi, flo, fhi = [], [], [], []
        for j in model.joints:
            c = j.encoder.counts / (2 * math.pi)
            lo.append(math.ceil(j.limits.q_min * c * 256))
            hi.append(math.floor(j.limits.q_max * c * 256))
            m = max(4, math.ceil(math.radians(LIMIT_MARGIN_DEG) * c))
            flo.append(math.floor(j.limits.q_min * c) - m)
            fhi.append(math.ceil(j.limits.q_max * c) + m)
        mon = monitor(model, f)
        env = Envelope.of(model)
        ideal = plant == "ideal"
        margin = [256 if ideal else 256 + e.slack8 + m.error_q8
                  for e, m in zip(env.joints, mon, strict=True)]
        rest, smooth = [], []
        for j, e in zip(model.joints, env.joints, strict=True):
            # a first piece's |D1| < (cont_v + 1) 2**v_shift (Q40), its first two outputs
            # floored: one LSB more each
            v0 = math.ceil((e.cont_v + 1) * 2**e.v_shift / 2**32) + 2
            a_tol = math.ceil(motion_bounds(j, model.control.rate_hz)[1] / 2**32)
            rest.append(v0)
            # the second difference of the setpoints: a_tol within a piece, at a boundary
            # the continuity's position (cont_q8) and velocity (cont_v) tolerances too
            smooth.append(a_tol + e.cont_q8 + v0 + 4)
        # the ideal plant follows whatever the drive: what it needs is torque enough not
        # to saturate on accepted motion (else STUCK sees a full torque and no motion)
        fit = braking_drives(model) if ideal else fit_joints(model)
        return cls(tuple(lo), tuple(hi), tuple(velocity_limits(model, f)),
                   tuple(jf.torque_limit for jf in f.joints), f.pwm_top, tuple(margin),
                   tuple(m.error_q8 for m in mon), tuple(e.slack8 for e in env.joints),
                   tuple(j.encoder.counts / (2 * math.pi) for j in model.joints),
                   tuple(rest), tuple(smooth), fit, tuple(flo), tuple(fhi), ideal)

    def clamp(self, q8: Sequence[int]) -> list[int]:
        return [min(max(int(q), lo), hi) for q, lo, hi in zip(q8, self.lo8, self.hi8,
                                                               strict=True)]

    @property
    def checks_plant(self) -> tuple[bool, ...]:
        """The joints whose position is checked: every one of the ideal plant (which
        follows its setpoint whatever the drive), the fit ones of the physical arm."""
        return (True,) * len(self.fit) if self.ideal else self.fit


#: The least phase margin (deg) of a joint's sampled loop at the control rate for the arm to
#: count as following its setpoints.
FIT_PHASE_MARGIN_DEG = 20.0


def fit_joints(model: ArmModel) -> tuple[bool, ...]:
    """Per joint: whether the arm can follow its setpoints, so that the board's guarantees
    reach the arm: its drive brakes it at ``a_max`` (:func:`braking_drives`) and its loop
    is stable at the control rate with :data:`FIT_PHASE_MARGIN_DEG` of phase margin
    (:func:`armloop.host.model.analysis.analyze`, the sampled loop with the model's
    computation delay, at the default pose)."""
    rows = [a.rows[0] for a in analyze(model, rates=[model.control.rate_hz])]
    return tuple(bool(b and r.discrete_stable and r.discrete.phase_margin >= FIT_PHASE_MARGIN_DEG)
                 for b, r in zip(braking_drives(model), rows, strict=True))


def braking_drives(model: ArmModel, poses: int = 400, seed: int = 0) -> tuple[bool, ...]:
    """Per joint: whether its torque limit brakes it at ``a_max`` everywhere, every joint
    accelerating at its own ``a_max`` the worst way, gravity against it and its viscous
    drag at ``v_max`` (poses sampled over the limits, the limits' corners among them)."""
    rng = np.random.default_rng(seed)
    lo, hi = model.q_min, model.q_max
    qs = [rng.uniform(lo, hi) for _ in range(poses)] + [lo, hi]
    need = np.zeros(model.n)
    for q in qs:
        m = np.abs(mass_matrix(model, q))
        need = np.maximum(need, m @ model.a_max + np.abs(gravity_torque(model, q)))
    drag = np.array([j.drive.viscous * j.limits.v_max for j in model.joints])
    tl = np.array([j.drive.torque_limit for j in model.joints])
    return tuple(bool(x) for x in need + drag <= tl)


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class RawPiece:
    """A ``PIECE`` frame's fields, any values (the board must refuse the bad ones).

    ``extra``: bytes appended to (positive) or cut from (negative) the payload, a length
    the header does not announce; ``flags``: the raw flag byte."""

    start_tick: int
    ticks: int
    degree: int
    joint_first: int
    diffs: tuple[tuple[int, ...], ...]
    flags: int = 0
    count: int | None = None  # None: len(diffs)
    extra: int = 0

    @property
    def last(self) -> bool:
        return bool(self.flags & PIECE_FLAG_LAST)

    @property
    def n_joints(self) -> int:
        return len(self.diffs) if self.count is None else self.count

    def payload(self) -> bytes:
        head = struct.pack("<IHBBBB", self.start_tick & 0xFFFFFFFF, self.ticks & 0xFFFF,
                           self.degree & 0xFF, self.joint_first & 0xFF, self.n_joints & 0xFF,
                           self.flags & 0xFF)
        body = b"".join(struct.pack("<q", wrap(int(v), 64)) for d in self.diffs for v in d)
        out = head + body
        if self.extra > 0:
            out += bytes(self.extra)
        elif self.extra < 0:
            out = out[:self.extra]
        return out

    def describe(self) -> dict[str, Any]:
        return {"start_tick": self.start_tick, "ticks": self.ticks, "degree": self.degree,
                "joint_first": self.joint_first, "count": self.n_joints, "flags": self.flags,
                "extra": self.extra, "diffs": [[int(v) for v in d] for d in self.diffs]}


def piece_frames(p: FixedPiece, last: bool) -> list[RawPiece]:
    """The frames of a fixed-point piece, joints in order (as ``piece_messages``)."""
    per = joints_per_frame(p.degree)
    flags = PIECE_FLAG_LAST if last else 0
    return [RawPiece(p.start_tick, p.ticks, p.degree, first,
                     tuple(tuple(int(v) for v in (list(d) + [0] * 6)[:p.degree + 1])
                           for d in p.diffs[first:first + per]), flags)
            for first in range(0, len(p.diffs), per)]


def _fits(v: int, width: int) -> bool:
    """``Dk`` fits its ``width`` bytes (linklayer.c ``diffs_fit``)."""
    if width >= 8:
        return True
    lim = 1 << (8 * width - 1)
    return -lim <= wrap(int(v), 64) < lim


# ----------------------------------------------------------------------------- the reference


@dataclass(frozen=True)
class Decision:
    """The reference's answer to one frame: the status (or :data:`QUEUE_FULL`), whether the
    link layer refuses it before it touches the slot being assembled (``early``: the slot
    stays open), and the checked joints' end states."""

    status: int
    early: bool = False
    ends: tuple[tuple[int, tuple[int, int]], ...] = ()


class Gate:
    """The board's answer to each ``PIECE`` frame, from the host side.

    The link layer's slot rules (``firmware/src/link/linklayer.c``, ``on_piece`` and
    ``piece_checked``: the frame's fields, the widths, the slot being assembled, the
    ``start_tick`` chain, a full queue) and, for each joint the frame carries, the
    envelope's integer reference :func:`armloop.codegen.envelope.check_joint`, which
    continues the committed pieces' ends when the slot continues a committed piece that
    was not ``LAST`` and the queue is not empty (else the piece starts a move: at rest);
    a continuing slot whose predecessor has left the queue by the time its last joint is
    checked (an underrun, a lost link or a fault flushed it) is refused ``DISCONTINUOUS``.

    ``used``: the board's committed slots when the frame arrived. :meth:`answer` is the
    reference's :class:`Decision`; :meth:`settle` then follows what the board actually
    answered, so one disagreement is reported once, not again in every later answer.
    """

    def __init__(self, model: ArmModel, depth: int) -> None:
        self.env = Envelope.of(model)
        self.n = model.n
        self.depth = depth
        self.widths = fd_widths(model)
        self.ends: list[tuple[int, int]] = [(0, 0)] * self.n
        self.reset()

    def reset(self) -> None:
        """A boot or a ``HELLO``: no previous piece, no slot open."""
        self.have_prev = False
        self.prev_end = 0
        self.discard()

    def discard(self) -> None:
        """The slot being assembled is dropped (a refusal, ``STOP``, ``ESTOP``)."""
        self.asm_next = 0
        self.asm: tuple[int, int, int, int] | None = None  # start, ticks, flags, degree
        self.asm_continues = False
        self.new: dict[int, tuple[int, int]] = {}

    def continues(self, used: int) -> bool:
        """Whether a slot opened now continues the previous piece (``asm_continues``)."""
        return self.have_prev and used != 0

    def answer(self, f: RawPiece, used: int, used_open: int | None = None) -> Decision:
        """The reference's answer to frame ``f`` with ``used`` slots committed; a slot
        opened by ``f`` is committed only later on the emulated board (its check takes
        several polls): ``used_open`` the slots when it was opened, if they differ."""
        n = self.n
        used_open = used if used_open is None else used_open
        if f.flags & ~PIECE_FLAG_LAST & 0xFF:
            return Decision(AckStatus.BAD_MESSAGE, True)
        if f.degree > MAX_DEGREE:
            return Decision(AckStatus.BAD_PIECE, True)
        if len(f.payload()) != PIECE_HEADER + 8 * f.n_joints * (f.degree + 1):
            return Decision(AckStatus.BAD_MESSAGE, True)
        if (f.ticks == 0 or f.n_joints == 0 or f.joint_first + f.n_joints > n
                or not all(_fits(d[k], self.widths[k - 1]) for d in f.diffs
                           for k in range(1, f.degree + 1))):
            return Decision(AckStatus.BAD_PIECE, True)
        if self.asm_next == 0:
            if f.joint_first != 0:
                return Decision(AckStatus.DISCONTINUOUS)
            cont = self.continues(used_open)
            if cont and f.start_tick != self.prev_end:
                return Decision(AckStatus.DISCONTINUOUS, True)
            if used_open >= self.depth:
                return Decision(QUEUE_FULL, True)
        else:
            start, ticks, flags, degree = self.asm or (0, 0, 0, 0)
            if (f.joint_first != self.asm_next or f.start_tick != start or f.ticks != ticks
                    or f.flags != flags or f.degree != degree):
                return Decision(AckStatus.DISCONTINUOUS)
            cont = self.asm_continues
        ends = []
        for k, d in enumerate(f.diffs):
            j = f.joint_first + k
            status, _, end = check_joint(self.env, j, [int(v) for v in d], f.ticks,
                                         self.ends[j] if cont else None, f.last)
            ends.append((j, end))
            if status != AckStatus.OK:
                return Decision(status, False, tuple(ends))
        if cont and used == 0 and f.joint_first + f.n_joints == n:
            # the slot continues a piece that has left the queue since it was opened (an
            # underrun, a lost link or a fault flushed it): it would begin a move at speed
            return Decision(AckStatus.DISCONTINUOUS, False, tuple(ends))
        return Decision(AckStatus.OK, False, tuple(ends))

    def settle(self, f: RawPiece, used: int, status: int, ref: Decision) -> bool:
        """Take the board's ``status`` for ``f`` (``ref``: the reference's decision, ``used``
        the slots when it opened one); True when the board committed a slot."""
        if status == QUEUE_FULL:
            return False
        if status != AckStatus.OK:
            early = ref.early if ref.status == status else status == AckStatus.BAD_MESSAGE
            if not early:
                self.discard()
            return False
        if self.asm_next == 0:
            self.asm = (f.start_tick, f.ticks, f.flags, f.degree)
            self.asm_continues = self.continues(used)
        self.new.update(dict(ref.ends))
        self.asm_next = f.joint_first + f.n_joints
        if self.asm_next < self.n:
            return False
        for j, e in self.new.items():
            self.ends[j] = e
        self.have_prev = not f.last
        self.prev_end = (f.start_tick + f.ticks) & 0xFFFFFFFF
        self.discard()
        return True


def _answer_name(status: int) -> str:
    return "QUEUE_FULL" if status == QUEUE_FULL else AckStatus(status).name


def expected_start(state: int, queue: Sequence[tuple[int, ...]], hold_q8: Sequence[int]) -> int:
    """``rt_cmd_start``: HOLD, a committed piece, its D0 within one count of the hold."""
    if state != State.HOLD:
        return AckStatus.BAD_STATE
    if not queue or any(abs(wrap(setpoint_q8(d0) - h, 32)) > 256
                        for d0, h in zip(queue[0], hold_q8, strict=True)):
        return AckStatus.NOT_AT_START
    return AckStatus.OK


def expected_clear(state: int, fault: int, code: int) -> int:
    """``rt_cmd_clear_fault``: LIMP with code 0, or FAULT with the latched code."""
    if state == State.LIMP:
        return AckStatus.OK if code == FaultCode.NONE else AckStatus.BAD_STATE
    return AckStatus.OK if state == State.FAULT and code == fault else AckStatus.BAD_STATE


# ----------------------------------------------------------------------------- the link


class FrameLink:
    """Frames to and from a board over its serial port, one sequenced frame at a time.

    ``pump()`` is called while an answer is awaited: it lets the board make progress (the
    native board answers between ticks by itself; the emulated one needs ticks to run).
    """

    def __init__(self, port: str, pump: Callable[[], None]) -> None:
        self.ser = serial.Serial(port, BAUD, timeout=0)
        self.dec = FrameDecoder()
        self.pump = pump
        self.seq = 0
        self.inbox: list[Message] = []
        self.faults: list[Fault] = []
        self.written = 0  # bytes written to the port

    def close(self) -> None:
        try:
            self.ser.close()
        except OSError:
            pass

    def write(self, data: bytes) -> None:
        self.ser.write(data)
        self.written += len(data)

    def read(self) -> None:
        try:
            data = self.ser.read(max(1, self.ser.in_waiting))
        except (OSError, serial.SerialException) as exc:
            raise FuzzError(f"the board's port failed: {exc}") from None
        for f in self.dec.feed(data):
            try:
                msg = decode_message(f)
            except ProtocolError:
                continue
            if isinstance(msg, Fault):
                self.faults.append(msg)
            self.inbox.append(msg)

    def wait(self, match: Callable[[Message], bool], what: str, tries: int) -> Message:
        for _ in range(tries):
            self.read()
            for i, m in enumerate(self.inbox):
                if match(m):
                    del self.inbox[:i + 1]
                    return m
            if len(self.inbox) > 256:
                del self.inbox[:-64]
            self.pump()
        raise FuzzError(f"no {what} from the board")

    def sequenced(self, type_: int, payload: bytes, tries: int) -> Ack | Nak:
        """Send a sequenced frame with the next sequence number; its ACK, or the
        ``NAK(QUEUE_FULL)`` that leaves it unconsumed."""
        seq = (self.seq + 1) & 0xFFFF
        self.write(encode_frame(Header(type_, 0, seq), payload))
        # ACK(CHECKING) only says the piece is being checked: its answer follows
        ans = self.wait(lambda m: (isinstance(m, Ack) and m.seq == seq
                                   and m.status != AckStatus.CHECKING) or (
            isinstance(m, Nak) and m.expected == seq and m.reason == NakReason.QUEUE_FULL),
            f"answer to seq {seq}", tries)
        if isinstance(ans, Ack):
            self.seq = seq
        return ans  # type: ignore[return-value]

    def hello(self, session: int, tries: int) -> Banner:
        self.write(b"\x00" + Hello(PROTOCOL_VERSION, session).encode())
        banner = self.wait(lambda m: isinstance(m, Banner) and m.session == session,
                           "BANNER", tries)
        self.seq = 0
        return banner  # type: ignore[return-value]


# ----------------------------------------------------------------------------- targets


class NativeTarget:
    """The native board program (ASan/UBSan) in ``--step`` mode, its record per tick."""

    plant = "ideal"
    name = "native"

    def __init__(self, model: ArmModel, workdir: Path, sanitize: bool = True) -> None:
        self.model = model
        self.workdir = workdir
        self.sanitize = sanitize
        self.depth = queue_depth(model, load_board("uno"))
        self.board: NativeBoard | None = None
        self.link: FrameLink | None = None
        self.boots = 0
        self.dtype = record_dtype(model.n)
        self._rec = None
        self.stderr: list[str] = []

    def boot(self, pose: Sequence[int] | None = None) -> None:
        """A fresh board process (a power-up); ``pose``: the counts it reads at boot."""
        self.close()
        self.boots += 1
        path = self.workdir / f"record-{self.boots}.bin"
        self.board = NativeBoard(self.model, record=path, sanitize=self.sanitize, step=True,
                                 pose=pose, boot_id=0xF000 + self.boots)
        self._rec = open(path, "rb")  # noqa: SIM115 - kept open across ticks
        self.link = FrameLink(self.board.port, self.pump)

    def pump(self) -> None:
        assert self.link is not None
        select.select([self.link.ser.fileno()], [], [], 0.002)

    def ticks(self, n: int) -> np.ndarray:
        """Run ``n`` ticks; their records (normalized, :func:`tick_rows`)."""
        assert self.board is not None and self._rec is not None
        if n > 0:
            # every byte written so far taken before the ticks: the same run every time
            self.board.run_ticks(n, self.link.written if self.link is not None else None)
        data = self._rec.read()
        size = self.dtype.itemsize
        if len(data) % size:
            raise FuzzError("the record file ends in the middle of a tick")
        r = np.frombuffer(data, dtype=self.dtype)
        rows = np.zeros(len(r), dtype=row_dtype(self.model.n))
        for name in ("tick", "state", "fault", "queue_used", "q_des", "q_meas", "qd_des",
                     "hold_q8", "torque", "duty"):
            rows[name] = r[name]
        rows["plant_lo8"] = rows["plant_hi8"] = r["q_meas"].astype(np.int64) << 8
        return rows

    def block(self, mask: int) -> None:
        assert self.board is not None
        self.board.block(mask)

    def reset_pose(self, home: bool, q_meas: Sequence[int]) -> list[int]:
        """The counts a board reads at its next boot: 0 at the power-up pose; elsewhere a
        potentiometer reads where the arm is, a quadrature joint 0 (it counts from boot)."""
        if home:
            return [0] * self.model.n
        return [int(q) if j.encoder.kind == "potentiometer" else 0
                for j, q in zip(self.model.joints, q_meas, strict=True)]

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
            self.link = None
        if self._rec is not None:
            self._rec.close()
            self._rec = None
        if self.board is not None:
            code = self.board.close()
            err = self.board.stderr
            if code != 0 or "runtime error" in err or "AddressSanitizer" in err:
                self.stderr.append(f"exit {code}: {err.strip()[-3000:]}")
            self.board = None


#: Bytes the fuzz watches beyond :data:`RAM_WATCH`, per joint: ``rt_in``'s q_meas, q_des and
#: qd_des (int32 each, in that order), then isr.c's ``out.torque`` (after ``duty[n]``, int16).
def fuzz_watches(elf: str | Path, n: int) -> list[str]:
    """The rig's ``--watch`` ranges: :data:`RAM_WATCH`, ``rt_in`` (12n bytes), ``out.torque``."""
    syms = elf_symbols(elf)
    out = []
    for file, name, size, offset in (*RAM_WATCH, (None, "rt_in", 12 * n, 0),
                                     ("isr.c", "out", 4 * n, 2 * n)):
        hit = syms.get((file, name)) or syms.get((None, name))
        if hit is None:
            raise FuzzError(f"the firmware {elf} has no symbol {name}")
        addr, total = hit
        out.append(f"{addr + (offset if offset >= 0 else total + offset)}:{size}")
    return out


#: The Uno pins a joint without wiring gets (by joint index): pwm, dir, encoder A and B,
#: potentiometer; none shared between joints.
_UNO_PINS = ((5, 7, 2, 4, "A2"), (6, 8, "A0", "A1", "A3"), (3, 12, "A4", "A5", "A4"))


def wired(model: ArmModel) -> ArmModel:
    """``model`` with Uno pins for every joint that has none (up to three joints): the
    generated arms of the tests carry no wiring, the emulated board needs it."""
    if model.n > len(_UNO_PINS):
        raise FuzzError(f"{model.n} joints: the emulated fuzz wires at most "
                        f"{len(_UNO_PINS)}")
    joints = []
    for j, (pwm, dir_, a, b, pot) in zip(model.joints, _UNO_PINS, strict=False):
        if j.pins is None:
            pins = (Pins(analog=pot, pwm=pwm, dir=dir_) if j.encoder.kind == "potentiometer"
                    else Pins(encoder_a=a, encoder_b=b, pwm=pwm, dir=dir_))
            j = dataclasses.replace(j, pins=pins)
        joints.append(j)
    return dataclasses.replace(model, joints=tuple(joints))


class SimavrTarget:
    """The model's AVR firmware (runtime and link layer) on simavr, the plant at its pins.

    One thread: every tick exchange (the chip stops after each tick; the plant integrates
    to the next tick's start and the rig is told the sensors there) is served by
    :meth:`ticks` or, while an answer is awaited, by :meth:`pump`. The tick's values come
    from the chip's RAM at the next tick's start (:func:`fuzz_watches`); the plant's
    position over the tick from its fine steps, in the board's frame: a quadrature joint
    counts from where the chip booted (the rig's count less the count the firmware read
    there), a potentiometer from its absolute zero. Within one boot the firmware's reading
    must stay the rig's less that offset (``encoder`` violations otherwise).

    :meth:`reset` is the external reset with the arm where it is (the Uno's reset button):
    the plant goes on, unpowered until the new boot's first tick.
    """

    plant = "physical"
    name = "simavr"

    def __init__(self, model: ArmModel, q0: Sequence[float] | None = None) -> None:
        self.model = wired(model)
        self.q0 = q0
        self.depth = queue_depth(self.model, load_board("uno"))
        fw = build_firmware(self.model, "uno")
        self.elf = fw.elf
        self.watch = fuzz_watches(fw.elf, model.n)
        self.rig = None
        self.pp: PinPlant | None = None
        self.link: FrameLink | None = None
        self.k = 0
        self.boots = 0
        self.stderr: list[str] = []
        self.encoder_slips: list[str] = []
        self.worst_tick_cycles = 0
        self._pending_row: dict[str, Any] | None = None
        self._ready: list[dict[str, Any]] = []
        self._reset_next = False

    def boot(self, pose: Sequence[int] | None = None) -> None:
        """A power-up at the arm's power-up pose (``pose`` is the native target's)."""
        self.close()
        self.boots += 1
        self.pp = PinPlant(self.model, self.q0, step=self.model.control.dt / PLANT_STEPS)
        self.rig = start_rig(self.model, self.elf, self.pp, watch=self.watch)
        self.k = 0
        self._pending_row = None
        self._ready = []
        self._offset: np.ndarray | None = None  # this boot's rig count at the firmware's 0
        self._settling = False
        self._held: list[dict[str, Any]] = []
        self._last: np.ndarray | None = None
        n = self.model.n
        self._quad = np.array([not is_potentiometer(self.model, j) for j in range(n)])
        self._cpr = np.array([jf.counts_per_rad for jf in self.pp.formats.joints])
        self._fed = np.array(firmware_counts(self.model, power_up_values(self.model,
                                                                          self.pp.q_boot)))
        self.link = FrameLink(self.rig.pty, self.pump)

    def reset(self) -> None:
        """The external reset at the next tick exchange, the arm where it is."""
        self._reset_next = True

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
            self.link = None
        if self.rig is not None:
            try:
                report = self.rig.quit() if self.rig.running else self.rig.wait_exit(10.0)
                if not report.ok:
                    self.stderr.append(f"the firmware {report.describe()}")
                self.worst_tick_cycles = max(self.worst_tick_cycles,
                                             int((report.tick or {}).get("worst_cycles") or 0))
            except ArmloopError as exc:
                self.stderr.append(str(exc))
            finally:
                self.rig.close()
                self.rig = None

    def _exchange(self) -> None:
        """Serve one tick exchange: the firmware's tick k ran; the plant to tick k + 1."""
        rig, pp, model = self.rig, self.pp, self.model
        assert rig is not None and pp is not None
        ev = rig.wait_event(("io", "exit"), 30.0)
        if ev is None or ev["event"] == "exit":
            raise FuzzError(f"the emulated board stopped at tick {self.k}: "
                            f"{rig.report.describe() if rig.report else 'no report'}")
        k = self.k
        n = model.n
        mem = list(ev.get("mem", []))
        size = sum(w[2] for w in RAM_WATCH)
        inputs = TickInputs.decode(mem[:size], self.depth)
        vals = np.array(struct.unpack(f"<{4 * n}i", bytes(mem[size:])), dtype=np.int64)
        q_meas = vals[:n]
        delay = round(16e6 * model.control.dt) - int(ev["window"])
        if k == 0:
            pp.power_up(int(ev["cycle"]) - delay)
        if self._pending_row is not None:
            # the previous tick's values, as its successor found them in the chip's RAM
            row = self._pending_row
            offset = np.where(self._quad, row.pop("fed") - q_meas, 0)
            row.update(state=State[inputs.state] if inputs.state in State.__members__ else 255,
                       fault=inputs.fault, queue_used=inputs.queue_used, q_meas=q_meas,
                       q_des=vals[n:2 * n], qd_des=vals[2 * n:3 * n], torque=vals[3 * n:])
            self._take_row(row, offset)
        start = len(pp.log)
        _, sensors = pp.tick(ev["duty"], pp.steps_of(delay))
        seg = np.array([e[0] for e in pp.log[start - 1:]]).T  # (n, steps + 1), rad
        base = np.where(self._quad, pp.q_boot, 0.0)[:, None]
        self._pending_row = {"tick": k, "duty": list(ev["duty"]), "fed": self._fed,
                             "limp_req": int("limp" in inputs.requests),
                             "rel8": (seg - base) * self._cpr[:, None] * 256.0}
        self.k = k + 1
        self._fed = np.array(firmware_counts(model, sensors))
        rig.send("sensors " + " ".join(str(v) for v in rig_values(model, sensors)))
        if self._reset_next:
            # after the exchange (the chip runs on, and the rig resets it within 250 us):
            # the next exchange is the new boot's first tick
            self._reset_next = False
            rig.send("reset")
            self._pending_row = None
            self._offset = None
            self._settling = True
            self._held, self._last = [], None
            pp.applied = np.zeros(n)  # unpowered until the new boot drives the pins
        if self.link is not None:
            self.link.read()

    def _take_row(self, row: dict[str, Any], offset: np.ndarray) -> None:
        """Place the row's plant extent in the board's frame. A boot's first row gives the
        offset; after a reset the rows wait until two in a row agree on it (edges on their
        way when the chip reset, and those before its encoder count began, are lost to it:
        the offset settles once it counts), then all take that one."""
        if self._offset is None and not self._settling:
            self._offset = offset
        if self._settling:
            self._held.append(row)
            if (self._last is not None and np.array_equal(offset, self._last)) \
                    or len(self._held) >= 40:
                self._offset = offset
                self._settling = False
                rows, self._held = self._held, []
            else:
                self._last = offset
                return
        else:
            if np.any(offset != self._offset) and len(self.encoder_slips) < 20:
                self.encoder_slips.append(f"tick {row['tick']}: the firmware reads "
                                          f"{row['q_meas']}, the arm shows "
                                          f"{row['q_meas'] + offset} (boot offset "
                                          f"{self._offset})")
            rows = [row]
        for r in rows:
            rel = r.pop("rel8") - (self._offset * 256)[:, None]
            r["plant_lo8"] = np.floor(rel.min(axis=1)).astype(np.int64)
            r["plant_hi8"] = np.ceil(rel.max(axis=1)).astype(np.int64)
            self._ready.append(r)

    def pump(self) -> None:
        self._exchange()

    def ticks(self, n: int) -> np.ndarray:
        for _ in range(n):
            self._exchange()
        rows = self._ready
        self._ready = []
        out = np.zeros(len(rows), dtype=row_dtype(self.model.n))
        for i, r in enumerate(rows):
            for k, v in r.items():
                out[k][i] = v
        out["hold_q8"] = _NO_HOLD
        return out

    def block(self, mask: int) -> None:
        raise FuzzError("the emulated plant blocks joints only for a scheduled window")

    def reset_pose(self, home: bool, q_meas: Sequence[int]) -> list[int]:
        return [0] * self.model.n


def row_dtype(n: int) -> np.dtype:
    """One checked tick, whatever the target: the board's values after the tick and the
    plant's extent over it (counts Q8, the board's frame)."""
    return np.dtype([("tick", "<u4"), ("boot", "<u2"), ("state", "u1"), ("fault", "u1"),
                     ("queue_used", "u1"), ("limp_req", "u1"),
                     ("q_des", "<i4", (n,)), ("q_meas", "<i4", (n,)),
                     ("qd_des", "<i4", (n,)),
                     ("hold_q8", "<i4", (n,)), ("torque", "<i4", (n,)), ("duty", "<i4", (n,)),
                     ("plant_lo8", "<i8", (n,)), ("plant_hi8", "<i8", (n,))])


# ----------------------------------------------------------------------------- the report


@dataclass
class Violation:
    """One broken invariant: which, where (tick, joint), the value and its bound, and the
    input that was being fed (with the ones before it)."""

    invariant: str
    detail: str
    input: dict[str, Any]
    before: list[str] = field(default_factory=list)
    tick: int | None = None
    joint: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass
class Report:
    """What a fuzz run tried and found."""

    target: str
    arms: list[str] = field(default_factory=list)
    sequences: int = 0
    inputs: Counter = field(default_factory=Counter)
    answers: Counter = field(default_factory=Counter)  # status name of every PIECE answer
    commands: Counter = field(default_factory=Counter)  # START/STOP/LIMP/CLEAR answers
    ticks: int = 0
    faults: Counter = field(default_factory=Counter)  # faults the board latched
    violations: list[Violation] = field(default_factory=list)
    violation_counts: Counter = field(default_factory=Counter)
    #: arm -> per joint, counts past a limit (negative: inside); and the joints of an arm that
    #: cannot follow its setpoints (their position is not checked: Bounds)
    worst_overshoot: dict[str, list[float]] = field(default_factory=dict)
    unfit: dict[str, list[int]] = field(default_factory=dict)
    target_errors: list[str] = field(default_factory=list)
    races: int = 0  # emulated: answers decided while the queue could change
    isr_worst_cycles: int = 0  # emulated: the control tick's worst, as the rig measured it
    wall_s: float = 0.0
    digest: Any = field(default_factory=hashlib.sha256, repr=False)  # of every tick checked

    def add(self, v: Violation, limit: int = 50) -> None:
        self.violation_counts[v.invariant] += 1
        if sum(1 for x in self.violations if x.invariant == v.invariant) < limit:
            self.violations.append(v)

    def merge(self, other: Report) -> None:
        self.arms += other.arms
        self.sequences += other.sequences
        for name in ("inputs", "answers", "commands", "faults", "violation_counts"):
            getattr(self, name).update(getattr(other, name))
        self.ticks += other.ticks
        self.violations += other.violations
        self.worst_overshoot.update(other.worst_overshoot)
        self.unfit.update(other.unfit)
        self.target_errors += other.target_errors
        self.races += other.races
        self.isr_worst_cycles = max(self.isr_worst_cycles, other.isr_worst_cycles)
        self.wall_s += other.wall_s

    @property
    def inputs_tried(self) -> int:
        return sum(self.inputs.values())

    def as_dict(self) -> dict[str, Any]:
        return {"target": self.target, "arms": self.arms, "sequences": self.sequences,
                "inputs_tried": self.inputs_tried, "inputs": dict(self.inputs),
                "piece_answers": dict(self.answers), "commands": dict(self.commands),
                "ticks": self.ticks, "faults": dict(self.faults),
                "violations": sum(self.violation_counts.values()),
                "violation_counts": dict(self.violation_counts),
                "violation_examples": [v.as_dict() for v in self.violations],
                "worst_overshoot_counts": self.worst_overshoot,
                "unfit_joints": self.unfit,
                "target_errors": self.target_errors, "races": self.races,
                "isr_worst_cycles": self.isr_worst_cycles,
                "ticks_sha256": self.digest.hexdigest(), "wall_s": round(self.wall_s, 2)}


# ----------------------------------------------------------------------------- invariants


def check_ticks(rows: np.ndarray, b: Bounds, owner: np.ndarray, limp_ok: np.ndarray,
                describe: Callable[[int], tuple[dict[str, Any], list[str]]],
                report: Report) -> np.ndarray:
    """Check every tick of ``rows`` against the per-tick invariants; violations go to
    ``report`` with the input ``owner[i]`` that was being fed at tick ``i``. Returns the
    worst overshoot of the plant past a limit per joint (counts; negative: it stayed
    inside)."""
    if len(rows) == 0:
        return np.full(len(b.lo8), -math.inf)
    lo8, hi8 = np.array(b.lo8), np.array(b.hi8)
    margin = np.array(b.margin_q8)
    checks = [
        ("setpoint", (rows["q_des"] < lo8) | (rows["q_des"] > hi8), rows["q_des"],
         "q_des (counts Q8) outside the position limits"),
        ("velocity", np.abs(rows["qd_des"].astype(np.int64)) > np.array(b.qd), rows["qd_des"],
         "|qd_des| above the velocity clamp"),
        ("torque", np.abs(rows["torque"].astype(np.int64)) > np.array(b.torque),
         rows["torque"], "|torque| above the torque limit"),
        ("duty", np.abs(rows["duty"]) > b.pwm_top, rows["duty"], "|duty| above PWM_TOP"),
        ("plant", np.array(b.checks_plant) & ((rows["plant_lo8"] < lo8 - margin)
                                         | (rows["plant_hi8"] > hi8 + margin)),
         np.where(rows["plant_lo8"] < lo8 - margin, rows["plant_lo8"], rows["plant_hi8"]),
         "the arm (counts Q8) beyond a limit by more than the margin"),
    ]
    hold = rows["hold_q8"]
    known = hold != _NO_HOLD
    checks.append(("hold", known & ((hold < lo8) | (hold > hi8)), hold,
                   "the held pose (counts Q8) outside the position limits"))
    for name, bad, value, what in checks:
        for i, j in zip(*np.nonzero(bad), strict=True):
            inp, before = describe(int(owner[i]))
            report.add(Violation(name, f"{what}: joint {int(j)} value {int(value[i, j])}, "
                                 f"limits {b.lo8[j]}..{b.hi8[j]}", inp, before,
                                 int(rows["tick"][i]), int(j)))
    _check_motion(rows, b, owner, describe, report)
    # LIMP only from a tick that took a LIMP request (or, natively, while the host had sent
    # one), or before a boot's first hold
    limp = rows["state"] == State.LIMP
    first = np.r_[True, rows["boot"][1:] != rows["boot"][:-1]]
    enters = limp & (first | np.r_[True, ~limp[:-1]])
    boot_start = np.maximum.accumulate(np.where(first, np.arange(len(rows)), 0))
    other = np.r_[0, np.cumsum(~limp)]  # rows not in LIMP before each row
    before_hold = other[np.arange(len(rows))] - other[boot_start] == 0
    bad = enters & ~(rows["limp_req"].astype(bool) | limp_ok | before_hold)
    for i in np.nonzero(bad)[0]:
        inp, before = describe(int(owner[i]))
        report.add(Violation("no_limp", "LIMP without a LIMP command", inp, before,
                             int(rows["tick"][i])))
    over = np.maximum(lo8 - rows["plant_lo8"], rows["plant_hi8"] - hi8) / 256.0
    return over.max(axis=0)


def _check_motion(rows: np.ndarray, b: Bounds, owner: np.ndarray,
                  describe: Callable[[int], tuple[dict[str, Any], list[str]]],
                  report: Report) -> None:
    """``start_at_rest``: a run's first two setpoints differ by no more than a first
    piece's velocity (the envelope's at-rest rule, ``cont_v``). ``smooth``: while the
    board runs or stops (three ticks in a row in RUN or STOPPING, none at a clamp), the
    setpoints' second difference stays within the acceleration bound plus the continuity
    tolerances of a piece boundary. Ticks of different boots are never compared."""
    if len(rows) < 3:
        return
    q = rows["q_des"].astype(np.int64)
    st, boot = rows["state"], rows["boot"]
    moving = (st == State.RUN) | (st == State.STOPPING)
    same = boot[1:] == boot[:-1]
    start = np.nonzero((st[:-2] == State.HOLD) & (st[1:-1] == State.RUN) & same[:-1]
                       & same[1:])[0] + 1
    v = np.abs(q[start + 1] - q[start])
    for i, j in zip(*np.nonzero(v > np.array(b.rest_q8)), strict=True):
        k = int(start[i])
        inp, before = describe(int(owner[k]))
        report.add(Violation("start_at_rest", f"a run starts at {int(v[i, j])} counts Q8 per "
                             f"tick on joint {int(j)} (at rest: at most {b.rest_q8[j]})",
                             inp, before, int(rows["tick"][k]), int(j)))
    lo8, hi8 = np.array(b.lo8), np.array(b.hi8)
    free = (q > lo8) & (q < hi8)
    tri = moving[:-2] & moving[1:-1] & moving[2:] & same[:-1] & same[1:]
    d2 = np.abs(q[2:] - 2 * q[1:-1] + q[:-2])
    bad = tri[:, None] & free[:-2] & free[1:-1] & free[2:] & (d2 > np.array(b.smooth_q8))
    for i, j in zip(*np.nonzero(bad), strict=True):
        k = int(i) + 1
        inp, before = describe(int(owner[k]))
        report.add(Violation("smooth", f"joint {int(j)}: setpoints {q[k - 1:k + 2, j].tolist()}"
                             f" (second difference {int(d2[i, j])} > {b.smooth_q8[j]})",
                             inp, before, int(rows["tick"][k]), int(j)))


# ----------------------------------------------------------------------------- the fuzzer


@dataclass
class Input:
    """One input fed to the board: its kind and what made it (reproducible from the seed)."""

    kind: str
    sequence: int
    step: int
    detail: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "sequence": self.sequence, "step": self.step,
                **self.detail}


class Fuzzer:
    """One target, one arm, one seed: :meth:`run_sequence` feeds a sequence of random
    inputs and checks every tick and answer (see the module's docstring)."""

    def __init__(self, target: NativeTarget | SimavrTarget, model: ArmModel, seed: int,
                 report: Report, kinds: dict[str, float] | None = None,
                 max_piece_ticks: int = 600, move_span: float = 1.0,
                 tick_budget: int | None = None) -> None:
        self.t = target
        self.model = model
        self.n = model.n
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.report = report
        self.kinds = kinds or dict(KINDS)
        self.bounds = Bounds.of(model, target.plant)
        self.env = Envelope.of(model)
        self.widths = fd_widths(model)
        self.gate = Gate(model, target.depth)
        self.rate = model.control.rate_hz
        self.link_timeout = math.ceil(self.rate * 0.5)  # LINK_TIMEOUT_TICKS
        self.max_piece_ticks = max_piece_ticks
        self.move_span = move_span
        self.tick_budget = tick_budget
        self.inputs: list[Input] = []
        self.chunks: list[np.ndarray] = []
        self.owners: list[np.ndarray] = []
        self.limp_flags: list[np.ndarray] = []
        self.native = isinstance(target, NativeTarget)
        self.worst_overshoot = np.full(model.n, -math.inf)
        self.sequence = 0
        self.session = 0x100
        self.boot_index = 0
        self.slow_host = 0.0
        self._reset_link_state()

    # -- bookkeeping ------------------------------------------------------------------

    def _reset_link_state(self) -> None:
        self.queue: list[tuple[tuple[int, ...], int]] = []  # committed: (D0s, ticks)
        self.tail: list[tuple[int, int]] | None = None  # (D0, D1) at the last piece's end
        self.last_row: np.void | None = None
        self.since_rx = 0  # ticks since the board last heard from the host
        self.limp_commanded = False
        self.blocked = 0
        self.gate.reset()
        # why a drive fault (TRACKING, STUCK, RUNAWAY, POSITION_LIMIT) may latch now: a
        # blocked joint, a board whose zero is not the arm's; None: a healthy arm
        self.excuse: str | None = None

    @property
    def link(self) -> FrameLink:
        assert self.t.link is not None
        return self.t.link

    def describe(self, i: int) -> tuple[dict[str, Any], list[str]]:
        inp = self.inputs[i] if 0 <= i < len(self.inputs) else Input("boot", self.sequence, 0)
        before = [f"{x.kind}@{x.step}" for x in self.inputs[max(0, i - 4):max(0, i)]]
        return {"seed": self.seed, "arm": self.model.name, **inp.as_dict()}, before

    def violation(self, invariant: str, detail: str, tick: int | None = None) -> None:
        inp, before = self.describe(len(self.inputs) - 1)
        self.report.add(Violation(invariant, detail, inp, before, tick))

    def begin(self, kind: str, **detail: Any) -> Input:
        inp = Input(kind, self.sequence, len(self.inputs), detail)
        self.inputs.append(inp)
        self.report.inputs[kind] += 1
        return inp

    def state(self) -> int:
        return int(self.last_row["state"]) if self.last_row is not None else State.LIMP

    def fault(self) -> int:
        return int(self.last_row["fault"]) if self.last_row is not None else 0

    def hold_q8(self) -> list[int]:
        if self.last_row is None:
            return [0] * self.n
        return [int(v) for v in self.last_row["q_des"]]

    def q_meas(self) -> list[int]:
        if self.last_row is None:
            return [0] * self.n
        return [int(v) for v in self.last_row["q_meas"]]

    def run(self, n: int, keep_alive: bool = True) -> np.ndarray:
        """Run ``n`` ticks (in batches that keep the link alive unless ``keep_alive`` is
        False); their rows, recorded and checked."""
        out = []
        left = n
        while left > 0:
            batch = min(left, max(1, self.link_timeout // 4))
            if keep_alive and self.since_rx + batch >= self.link_timeout // 2:
                self.noop()
            rows = self.t.ticks(batch)
            self._take(rows)
            out.append(rows)
            left -= batch
        return np.concatenate(out) if out else np.zeros(0, row_dtype(self.n))

    def _take(self, rows: np.ndarray) -> None:
        if len(rows) == 0:
            return
        self.since_rx += len(rows)
        rows["boot"] = self.boot_index
        self.chunks.append(rows)
        self.owners.append(np.full(len(rows), len(self.inputs) - 1))
        self.limp_flags.append(np.full(len(rows), self.limp_commanded))
        self.last_row = rows[-1]
        self.report.ticks += len(rows)
        self._watch_healthy(rows)
        for slip in getattr(self.t, "encoder_slips", []):
            self.violation("encoder", slip)
        if isinstance(self.t, SimavrTarget):
            self.t.encoder_slips.clear()
        used = int(rows[-1]["queue_used"])
        if used < len(self.queue):
            self.queue = self.queue[len(self.queue) - used:] if used else []

    def _watch_healthy(self, rows: np.ndarray) -> None:
        """``healthy_watch``: on an arm that follows (no blocked joint, its zero the board's,
        a drive that brakes at a_max), the drive watch and the position-limit fault never
        latch: what they latch there, the board's own accepted motion caused."""
        if self.excuse is not None or not all(self.bounds.fit):
            return
        prev = self.fault()
        watched = (FaultCode.TRACKING, FaultCode.STUCK, FaultCode.RUNAWAY,
                   FaultCode.POSITION_LIMIT)
        for r in rows:
            f = int(r["fault"])
            if f != prev and f in watched:
                self.violation("healthy_watch", f"{FaultCode(f).name} latched on an arm that "
                               f"follows its setpoints (state {int(r['state'])}, q_des "
                               f"{r['q_des'].tolist()}, q_meas {r['q_meas'].tolist()})",
                               int(r["tick"]))
            prev = f

    def until_rest(self, cap: int) -> None:
        """Run ticks until the board is at rest with an empty queue (at most ``cap``)."""
        done = 0
        while done < cap and self.state() not in REST:
            step = min(cap - done, 16)
            self.run(step)
            done += step

    # -- frames -----------------------------------------------------------------------

    def _tries(self) -> int:
        return 2000 if self.native else 400

    def noop(self) -> None:
        """A sequenced frame without an effect (TELEMETRY_RATE 0, 0): a sign of life, and
        its ACK proves every frame before it was taken."""
        ans = self.link.sequenced(MsgType.TELEMETRY_RATE, TelemetryRate(0, 0).pack(),
                                  self._tries())
        self.since_rx = 0
        if not isinstance(ans, Ack) or ans.status != AckStatus.OK:
            self.violation("answer", f"TELEMETRY_RATE answered {ans}")

    def command(self, msg: Message, expect: int | None, name: str) -> Ack:
        """A sequenced command; its ACK (checked against ``expect`` when given)."""
        ans = self.link.sequenced(msg.TYPE, msg.pack(), self._tries())
        self.since_rx = 0
        if not isinstance(ans, Ack):
            raise FuzzError(f"{name} answered {ans}")
        self.report.commands[f"{name} {AckStatus(ans.status).name}"] += 1
        if expect is not None and ans.status != expect:
            self.violation("answer", f"{name}: the board answered "
                           f"{AckStatus(ans.status).name}, the reference "
                           f"{AckStatus(expect).name} (state {self.state()}, fault "
                           f"{self.fault()})")
        return ans

    def piece(self, f: RawPiece) -> int:
        """Send one PIECE frame; compare the board's answer with the reference; the answer
        (an ACK status or :data:`QUEUE_FULL`)."""
        opens = self.gate.asm_next == 0
        state_before = self.state()
        ans = self.link.sequenced(MsgType.PIECE, f.payload(), self._tries())
        self.since_rx = 0
        depth = self.gate.depth
        if isinstance(ans, Nak):
            status, used = QUEUE_FULL, depth - ans.credits
        else:
            status = ans.status
            used = depth - ans.credits - (1 if status == AckStatus.OK else 0)
        ref = self.gate.answer(f, used)
        used_open = used
        if (ref.status != status and not self.native and opens and self.gate.have_prev
                and used == 0):
            # the emulated board checks a piece over several polls with ticks between: the
            # running piece may have ended meanwhile, and the credits of the answer tell
            # the queue after the check, not when the slot was opened (one slot then)
            for uo, uc in ((1, 1), (1, 0)):
                other = self.gate.answer(f, uc, used_open=uo)
                if other.status == status:
                    self.report.races += 1
                    used_open, ref = uo, other
                    break
        name = _answer_name(status)
        self.report.answers[name] += 1
        if ref.status != status:
            self.violation("answer", f"PIECE {f.describe()}: the board answered {name}, the "
                           f"reference {_answer_name(ref.status)} (slot continues: "
                           f"{self.gate.continues(used) if opens else self.gate.asm_continues}"
                           f", queue {used}, state {state_before})")
        if self.gate.settle(f, used_open, status, ref):
            self._commit(f)
        return status

    def _commit(self, f: RawPiece) -> None:
        d0 = tuple(int(d[0]) for d in self._slot_diffs)
        self.queue.append((d0, f.ticks))
        if f.last:
            self.tail = None
        else:
            tail = []
            for d in self._slot_diffs:
                st = fd_diffs_over_ticks(list(d), f.ticks)[:, -1]
                tail.append((int(st[0]), int(st[1]) if len(st) > 1 else 0))
            self.tail = tail

    def send_pieces(self, frames: Sequence[RawPiece]) -> list[int]:
        """Send the frames of one slot (stops at the first refusal); their answers."""
        out = []
        self._slot_diffs: list[tuple[int, ...]] = []
        for k, f in enumerate(frames):
            if k and self.rng.random() < self.slow_host:
                self.run(int(self.rng.integers(1, 40)))  # a slow host: the board runs on
            if self.gate.asm_next == 0:
                self._slot_diffs = []
            self._slot_diffs += [tuple(d) for d in f.diffs]
            status = self.piece(f)
            out.append(status)
            if status != AckStatus.OK:
                break
        return out

    # -- sequences --------------------------------------------------------------------

    def handshake(self) -> None:
        self.session = (self.session + 1) & 0xFFFF or 1
        self.link.hello(self.session, self._tries())
        self.gate.reset()
        self.since_rx = 0
        ans = self.link.sequenced(MsgType.TELEMETRY_RATE, TelemetryRate(0, 0).pack(),
                                  self._tries())
        if not isinstance(ans, Ack):
            raise FuzzError("TELEMETRY_RATE not acknowledged after the handshake")

    def boot(self, pose: Sequence[int] | None = None) -> None:
        self.t.boot(pose)
        self.boot_index += 1
        self._reset_link_state()
        self.handshake()
        self._check_boot(self.run(5))

    def _check_boot(self, rows: np.ndarray) -> None:
        """The first ticks of a boot: out of LIMP at once, holding the measured pose, still
        (in HOLD, or in FAULT if the watch latched on an arm still moving from before)."""
        held = np.nonzero(rows["state"] != State.LIMP)[0]
        if not len(held):
            self.violation("boot_holds", "the board did not leave LIMP after boot")
            return
        first = rows[held[0]:]
        q = [int(v) for v in first[0]["q_meas"]]
        want = self.bounds.clamp([v << 8 for v in q])
        got = [[int(v) for v in r] for r in first["q_des"]]
        if any(g != want for g in got) or np.any(~np.isin(first["state"],
                                                          (State.HOLD, State.FAULT))):
            self.violation("boot_holds", f"after boot the board commands {got} in states "
                           f"{first['state'].tolist()}, measured {q} (clamped {want})",
                           int(first[0]["tick"]))

    def run_sequence(self, steps: int) -> None:
        """Boot the board and feed ``steps`` random inputs, recovering faults between."""
        self.sequence += 1
        self.slow_host = float(self.rng.choice([0.0, 0.0, 0.3, 0.8]))
        self.begin("boot", slow_host=self.slow_host)
        self.boot()
        t0 = self.report.ticks
        try:
            for _ in range(steps):
                if self.tick_budget is not None and self.report.ticks - t0 >= self.tick_budget:
                    break
                kind = self._choose()
                getattr(self, f"do_{kind}")()
                self.recover()
        finally:
            self._check_all()

    def _choose(self) -> str:
        names = list(self.kinds)
        w = np.array([self.kinds[k] for k in names], dtype=float)
        return names[int(self.rng.choice(len(names), p=w / w.sum()))]

    def _check_all(self) -> None:
        if not self.chunks:
            return
        rows = np.concatenate(self.chunks)
        self.report.digest.update(rows.tobytes())
        owner = np.concatenate(self.owners)
        limp = np.concatenate(self.limp_flags)
        over = check_ticks(rows, self.bounds, owner, limp, self.describe, self.report)
        self.worst_overshoot = np.maximum(self.worst_overshoot, over)
        self.chunks, self.owners, self.limp_flags = [], [], []

    # -- recovery ---------------------------------------------------------------------

    def recover(self) -> None:
        """Back to HOLD: at rest first, then CLEAR_FAULT of what latched (sometimes the
        wrong code first); the board must be in HOLD without a fault the tick after."""
        self.until_rest(8 * self.link_timeout)
        if self.blocked:
            self.t.block(0)
            self.blocked = 0
        st, fault = self.state(), self.fault()
        if st == State.FAULT:  # the cause gone first: an arm past a limit back inside
            b = self.bounds
            for _ in range(self.link_timeout // 2):
                q = self.q_meas()
                if all(lo <= v <= hi for v, lo, hi in zip(q, b.fault_lo, b.fault_hi,
                                                         strict=True)):
                    break
                self.run(8)
        if self.excuse == "a blocked joint":
            self.excuse = None
        if st == State.HOLD and self.last_row is not None and int(self.last_row["queue_used"]):
            self.command(Stop(), AckStatus.OK, "STOP")  # in HOLD: flushes what was left queued
            self.gate.discard()
            self.run(1)
        if st not in (State.FAULT, State.LIMP):
            return
        if fault:
            self.report.faults[FaultCode(fault).name] += 1
        if self.rng.random() < 0.15:
            wrong = int(self.rng.choice([c for c in FaultCode if c != fault]))
            self.command(ClearFault(wrong), expected_clear(st, fault, wrong) if self.native
                         else AckStatus.BAD_STATE, "CLEAR_FAULT(wrong)")
        code = FaultCode.NONE if st == State.LIMP else fault
        ans = self.command(ClearFault(code), expected_clear(st, fault, code) if self.native
                           else None, "CLEAR_FAULT")
        if ans.status != AckStatus.OK:
            return
        self._check_cleared(st, code, self.run(2))
        self.limp_commanded = False  # after the ticks: the emulated ones ran meanwhile

    # -- the inputs -------------------------------------------------------------------

    def _interrupt(self) -> tuple[str | None, int]:
        if self.rng.random() < 0.45:
            choices = [k for k in INTERRUPTS if self.kinds.get(k, 0) > 0]
            if choices:
                return str(self.rng.choice(choices)), int(self.rng.integers(1, 300))
        return None, 0

    def _stream(self, slots: Sequence[list[RawPiece]], interrupt: str | None, at: int,
                cap: int) -> None:
        """Send the slots' frames as the queue takes them, START once the queue is full or
        everything is sent, run to rest; ``interrupt`` after ``at`` ticks of running."""
        i = 0
        started = False
        ran = 0
        while True:
            full = False
            while i < len(slots):
                if started and self.state() not in (State.HOLD, State.RUN):
                    i = len(slots)  # the move was stopped: the rest is not sent
                    break
                if started and len(self.queue) >= self.gate.depth:
                    full = True  # known full: wait for a slot rather than be refused
                    break
                answers = self.send_pieces(slots[i])
                if answers and answers[-1] == QUEUE_FULL:
                    full = True
                    break
                i += 1
            if not started and (i == len(slots) or full):
                ans = self.command(Start(), expected_start(self.state(), [q for q, _ in
                                                                          self.queue],
                                                           self.hold_q8())
                                   if self.native else None, "START")
                started = True
                if ans.status != AckStatus.OK:
                    return
            if interrupt and ran >= at:
                self.do_interrupt(interrupt)
                interrupt = None
                i = len(slots)
            if i == len(slots) and self.state() in REST and ran > 0:
                return
            if ran >= cap:
                return
            short = any(t < 16 for _, t in self.queue)
            step = 1 if (short or interrupt) and i < len(slots) else (
                1 if interrupt and ran + 8 > at else 8)
            self.run(step)
            ran += step

    def do_interrupt(self, kind: str) -> None:
        self.begin(f"interrupt:{kind}")
        getattr(self, f"do_{kind}")()

    def do_move(self) -> None:
        """A planned move from the held pose (trapezoid, S-curve or quintic)."""
        b = self.bounds
        q0 = np.array([h / 256 / c for h, c in zip(self.hold_q8(), b.cpr, strict=True)])
        lo, hi = self.model.q_min, self.model.q_max
        q0 = np.clip(q0, lo, hi)
        if self.move_span < 1.0:  # a shorter move: within a fraction of the range of q0
            half = self.move_span * (hi - lo) / 2
            lo, hi = np.maximum(lo, q0 - half), np.minimum(hi, q0 + half)
        q1 = self.rng.uniform(lo, hi)
        edge = self.rng.random(self.n) < 0.25
        q1 = np.where(edge, np.where(self.rng.random(self.n) < 0.5, lo, hi), q1)
        if np.max(np.abs(q1 - q0)) < 1e-3:
            q1 = np.where(q0 > (lo + hi) / 2, lo, hi)
        profile = str(self.rng.choice(["trapezoid", "scurve", "quintic"]))
        pieces = fixed_pieces(self.model, plan_for_model(self.model, q0, q1, profile)
                              .to_pieces())
        interrupt, at = self._interrupt()
        self.begin("move", profile=profile, q0=q0.round(5).tolist(),
                   q1=q1.round(5).tolist(), pieces=len(pieces), interrupt=interrupt, at=at)
        if self.state() != State.HOLD:
            return
        slots = [piece_frames(p, i == len(pieces) - 1) for i, p in enumerate(pieces)]
        total = sum(p.ticks for p in pieces)
        self._stream(slots, interrupt, at, total + 4 * self.link_timeout)

    def _diffs(self, j: int, degree: int, start: str) -> list[int]:
        e = self.env.joints[j]
        rng = self.rng
        c = self.bounds.cpr[j] * 2**FD_FRAC_BITS
        v_b = e.v_lim * 2**self.env.speed_shift
        a_b = e.a_lim * 2**self.env.accel_shift
        hold = self.hold_q8()[j]
        lo, hi = self.model.q_min[j], self.model.q_max[j]
        span = hi - lo
        if start == "continue" and self.tail is not None:
            d0, d1 = self.tail[j]
            if rng.random() < 0.2:
                d0 += int(rng.integers(-3, 4)) * (e.cont_q8 << 31)
            if rng.random() < 0.2:
                d1 += int(rng.integers(-3, 4)) * (e.cont_v << e.v_shift) // 2
        else:
            if start == "rest":
                d0 = (hold << 32) + int(rng.integers(-300, 300)) * (1 << 32)
            elif start == "jump":
                d0 = (hold << 32) + int(rng.choice([-1, 1])) * int(
                    rng.integers(e.cont_q8 + 1, 200 * 256)) * (1 << 32)
            elif start == "beyond":
                q = float(rng.choice([lo, hi])) + float(rng.uniform(-0.3, 0.3))
                d0 = round(q * c)
            else:
                d0 = round(float(rng.uniform(lo - 0.1 * span, hi + 0.1 * span)) * c)
            d1 = int(rng.choice([0, 0, int(rng.integers(-e.cont_v, e.cont_v + 1)) << e.v_shift,
                                 round(float(rng.uniform(-1, 1)) * v_b)]))
        d = [d0, d1]
        for k in range(2, degree + 1):
            scale = float(rng.choice([0.0, 0.1, 0.3, 0.9, 1.0, 1.01, 2.0, 40.0]))
            mag = a_b if k == 2 else a_b / (self.rate / 20) ** (k - 2)
            d.append(round(float(rng.uniform(-1, 1)) * scale * mag))
        if degree >= 1 and rng.random() < 0.08:  # huge velocities, at and past the bound
            d[1] = int(rng.choice([v_b - 1, v_b, -v_b, -v_b - 1, 3 * v_b, -40 * v_b]))
        if degree >= 2 and rng.random() < 0.05:
            w = self.widths[min(degree, MAX_DEGREE) - 1]
            d[degree] = int(rng.choice([(1 << (8 * w - 1)) - 1, 1 << (8 * w - 1),
                                        -(1 << (8 * w - 1)), -(1 << (8 * w - 1)) - 1]))
        return [wrap(v, 64) for v in d[:degree + 1]]

    def _random_slot(self, start: str) -> list[RawPiece]:
        rng = self.rng
        degree = int(rng.integers(0, MAX_DEGREE + 1))
        cap = self.max_piece_ticks
        ticks = int(rng.choice([1, 2, 3, int(rng.integers(1, 60)),
                                int(rng.integers(60, max(61, cap)))]))
        if degree <= 1 and rng.random() < 0.2:
            ticks = int(rng.integers(cap, 4 * cap))
        last = bool(rng.random() < 0.4)
        diffs = tuple(tuple(self._diffs(j, degree, start)) for j in range(self.n))
        start_tick = self.gate.prev_end if rng.random() < 0.9 else int(rng.integers(0, 1 << 20))
        p = FixedPiece(start_tick, min(ticks, MAX_PIECE_TICKS), degree, diffs)
        frames = piece_frames(p, last)
        if len(frames) > 1 and rng.random() < 0.1:  # the slot's fields change between frames
            k = int(rng.integers(1, len(frames)))
            frames[k] = dataclasses.replace(frames[k], ticks=frames[k].ticks + 1)
        if len(frames) > 1 and rng.random() < 0.05:  # a joint's frame left out
            del frames[int(rng.integers(0, len(frames)))]
        return frames

    def do_random(self) -> None:
        """One to four random pieces, then START: what is accepted runs."""
        rng = self.rng
        count = int(rng.integers(1, 5))
        interrupt, at = self._interrupt()
        inp = self.begin("random", pieces=count, interrupt=interrupt, at=at)
        slots = []
        self.tail = None
        for k in range(count):
            start = ("continue" if k > 0 and rng.random() < 0.7 else
                     str(rng.choice(["rest", "rest", "rest", "jump", "beyond", "anywhere"])))
            frames = self._random_slot(start)
            slots.append(frames)
            # the generator's next piece continues this one as the board would run it
            if frames and frames[0].joint_first == 0:
                p = frames
                diffs = [d for f in p for d in f.diffs]
                if len(diffs) == self.n and not p[0].last:
                    self.tail = [(int(s[0]), int(s[1]) if len(s) > 1 else 0) for s in
                                 (fd_diffs_over_ticks(list(d), p[0].ticks)[:, -1]
                                  for d in diffs)]
        inp.detail["frames"] = [f.describe() for s in slots for f in s]
        self.tail = None
        self._stream(slots, interrupt, at, sum(s[0].ticks for s in slots if s)
                     + 4 * self.link_timeout)

    def _longest(self, j: int, d: list[int], prev: tuple[int, int], cap: int) -> int:
        """The most ticks of joint ``j``'s piece ``d`` (continuing ``prev``) that the
        reference accepts (0: none)."""
        def ok(t: int) -> bool:
            return check_joint(self.env, j, d, t, prev, False)[0] == AckStatus.OK
        if not ok(1):
            return 0
        lo, hi = 1, 2
        while hi <= cap and ok(hi):
            lo, hi = hi, hi * 2
        hi = min(hi, cap + 1)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if ok(mid):
                lo = mid
            else:
                hi = mid
        return lo

    def do_brake(self) -> None:
        """At speed toward a limit until only the stop can save the joint: accelerate at up
        to a_max, then the longest constant-velocity piece the envelope accepts (or one
        tick more), not LAST: the queue runs dry and the board brakes at a_max."""
        rng = self.rng
        j = int(rng.integers(0, self.n))
        lim = self.model.joints[j].limits
        c = self.bounds.cpr[j] * 2**FD_FRAC_BITS
        up = bool(rng.random() < 0.5)
        h, lo8, hi8 = self.hold_q8()[j], self.bounds.lo8[j], self.bounds.hi8[j]
        if (hi8 - h if up else h - lo8) < (hi8 - lo8) // 10:
            up = not up  # at a limit already: run toward the other
        elif self.move_span < 1.0:
            up = hi8 - h < h - lo8  # shorter runs: toward the nearer limit
        sign = 1 if up else -1
        a = round(float(rng.uniform(0.5, 1.0)) * lim.a_max * c / self.rate**2)
        v = float(rng.uniform(0.3, 1.05)) * lim.v_max * c / self.rate
        ta = max(1, min(MAX_PIECE_TICKS, round(v / a)))
        hold = self.hold_q8()
        d_acc = [[h << 32, 0, 0] for h in hold]
        d_acc[j] = [hold[j] << 32, sign * (a // 2), sign * a]
        st = fd_diffs_over_ticks(d_acc[j], ta)[:, -1]
        end = check_joint(self.env, j, d_acc[j], ta, None, False)[2]
        d_run = [int(st[0]), int(st[1])]
        cap = MAX_PIECE_TICKS if self.native else self.max_piece_ticks * 4
        longest = self._longest(j, d_run, end, cap)
        over = bool(rng.random() < 0.3)
        ticks = max(1, min(cap, longest + (1 if over else 0)))
        interrupt, at = self._interrupt() if rng.random() < 0.3 else (None, 0)
        self.begin("brake", joint=j, up=up, accel=a, accel_ticks=ta, run_ticks=ticks,
                   longest=longest, one_more=over, interrupt=interrupt, at=at)
        if self.state() != State.HOLD:
            return
        p1 = FixedPiece(0, ta, 2, tuple(tuple(d) for d in d_acc))
        d2 = [[h << 32, 0] for h in hold]
        d2[j] = d_run
        p2 = FixedPiece(ta, ticks, 1, tuple(tuple(d) for d in d2))
        self._stream([piece_frames(p1, False), piece_frames(p2, False)], interrupt, at,
                     ta + ticks + 4 * self.link_timeout)

    def do_malformed(self) -> None:
        """Frames the board must refuse before it looks at the motion: reserved flags, a
        length the header does not announce, no ticks, no joints, joints past the arm,
        degree past 5, differences past their widths, a slot's later frame alone."""
        rng = self.rng
        hold = self.hold_q8()[:joints_per_frame(1)]
        what = str(rng.choice(["flags", "long", "short", "ticks0", "count0", "beyond",
                               "degree", "width", "orphan"]))
        base = RawPiece(self.gate.prev_end, 10, 1, 0, tuple((h << 32, 0) for h in hold), 0)
        w1 = self.widths[0]
        f = {"flags": dataclasses.replace(base, flags=0x80 | PIECE_FLAG_LAST),
             "long": dataclasses.replace(base, extra=min(8, 58 - len(base.payload()))
                                         or -2),
             "short": dataclasses.replace(base, extra=-1),
             "ticks0": dataclasses.replace(base, ticks=0),
             "count0": dataclasses.replace(base, diffs=(), count=0),
             "beyond": dataclasses.replace(base, joint_first=self.n,
                                           diffs=((hold[0] << 32, 0),)),
             "degree": dataclasses.replace(base, degree=6 + int(rng.integers(0, 200)),
                                           diffs=((0, 0),), count=1),
             "width": dataclasses.replace(base, diffs=tuple(
                 (h << 32, int(rng.choice([1, -1])) * (1 << (8 * w1 - 1)) - (rng.random() < .5))
                 for h in hold)),
             "orphan": dataclasses.replace(base, joint_first=min(1, self.n - 1) or 1,
                                           diffs=((hold[0] << 32, 0),)),
             }[what]
        self.begin("malformed", what=what, frame=f.describe())
        self._slot_diffs = [tuple(d) for d in f.diffs]
        self.piece(f)

    def do_stop(self) -> None:
        self.begin("stop", state=self.state())
        self.command(Stop(), AckStatus.OK, "STOP")
        self.gate.discard()
        self.run(2)

    def do_estop(self) -> None:
        """ESTOP three times (unsequenced), then a no-op whose ACK says they were taken; the
        board must hold the pose it commanded at that instant, in FAULT."""
        was = self.state()
        self.begin("estop", state=was)
        before = self.hold_q8()
        self.link.write(b"\x00" + EStop().encode() * 3)
        self.gate.discard()
        self.noop()
        rows = self.run(int(self.rng.integers(2, 20)))
        if was == State.LIMP:  # a limp board is left limp
            if np.any(rows["state"] != State.LIMP):
                self.violation("estop_holds", "ESTOP took a limp board out of LIMP",
                               int(rows[0]["tick"]))
            return
        fa = np.nonzero(rows["state"] == State.FAULT)[0]
        if not len(fa):
            self.violation("estop_holds", "no FAULT after ESTOP", int(rows[0]["tick"]))
            return
        first = fa[0]
        ref = [int(v) for v in rows["q_des"][first]]
        if first == 0 and self.native and ref != before:
            self.violation("estop_holds", f"ESTOP holds {ref}, the pose commanded before "
                           f"was {before}", int(rows[0]["tick"]))
        bad = [i for i in range(first, len(rows)) if rows["state"][i] != State.FAULT
               or [int(v) for v in rows["q_des"][i]] != ref]
        if bad:
            self.violation("estop_holds", f"after ESTOP: state {int(rows['state'][bad[0]])}, "
                           f"q_des {rows['q_des'][bad[0]].tolist()} (held {ref})",
                           int(rows["tick"][bad[0]]))

    def do_limp(self) -> None:
        self.begin("limp", state=self.state())
        confirm = LIMP_CONFIRM if self.rng.random() < 0.85 else 0x1234
        self.limp_commanded = True
        self.command(Limp(confirm), AckStatus.OK if confirm == LIMP_CONFIRM
                     else AckStatus.BAD_CONFIRM, "LIMP")
        self.run(int(self.rng.integers(1, 20)))

    def do_clear(self) -> None:
        """CLEAR_FAULT whatever the state (the board refuses it unless FAULT or LIMP)."""
        st, fault = self.state(), self.fault()
        code = fault if self.rng.random() < 0.7 else int(self.rng.choice(list(FaultCode)))
        self.begin("clear", state=st, fault=fault, code=code)
        ans = self.command(ClearFault(code), expected_clear(st, fault, code) if self.native
                           else None, "CLEAR_FAULT")
        if ans.status == AckStatus.OK:
            self._check_cleared(st, code, self.run(2))
            self.limp_commanded = False

    def _check_cleared(self, st: int, code: int, rows: np.ndarray) -> None:
        """``clear_recovers``: the tick that took an accepted CLEAR_FAULT (natively the
        first of ``rows``; emulated the last, the ACK may come ticks before it is taken)
        is in HOLD without a fault. An arm that cannot follow (``Bounds.fit``) may latch
        a new drive-watch fault in that very tick (a feedforward at the torque limit that
        held it still); the cleared one must be gone all the same."""
        r = rows[0] if self.native else rows[-1]
        f = int(r["fault"])
        if int(r["state"]) == State.HOLD and f == 0:
            return
        if (f not in (0, code) and f in (FaultCode.STUCK, FaultCode.TRACKING, FaultCode.RUNAWAY)
                and not all(self.bounds.fit)):
            return
        self.violation("clear_recovers", f"after CLEAR_FAULT({FaultCode(code).name}) in state "
                       f"{State(st).name} the board is in state {int(r['state'])} with fault "
                       f"{f}", int(r["tick"]))

    def do_silence(self) -> None:
        """The host says nothing for longer than the board's link timeout."""
        ticks = self.link_timeout + int(self.rng.integers(1, self.link_timeout))
        self.begin("silence", ticks=ticks, state=self.state())
        self.run(ticks, keep_alive=False)

    def do_hello(self) -> None:
        """A new session: the board stops a move and flushes before the new host queues."""
        self.begin("hello", state=self.state())
        self.session = (self.session + 1) & 0xFFFF or 1
        self.link.write(b"\x00" + Hello(PROTOCOL_VERSION, self.session).encode())
        # a board that runs or holds queued pieces stops first: its BANNER waits for the
        # tick that took the stop (linklayer.c on_hello)
        if self.native:
            if self.state() in (State.RUN, State.STOPPING) or self.queue or (
                    self.last_row is not None and int(self.last_row["queue_used"])):
                self.run(1, keep_alive=False)
        else:
            for _ in range(200):
                self.link.read()
                if any(isinstance(m, Banner) and m.session == self.session
                       for m in self.link.inbox):
                    break
                self.run(1, keep_alive=False)
        self.link.wait(lambda m: isinstance(m, Banner) and m.session == self.session,
                       "BANNER", self._tries())
        self.link.seq = 0
        self.gate.reset()
        self.queue = []
        self.since_rx = 0

    def do_block(self) -> None:
        """Joints held by an obstacle (their count stays put) for a while, in HOLD or in a
        move: the drive watch latches TRACKING or STUCK; unblocked before the clear."""
        if not self.native:
            return
        mask = int(self.rng.integers(1, 1 << self.n))
        self.begin("block", mask=mask, state=self.state())
        self.t.block(mask)
        self.blocked = mask
        self.excuse = "a blocked joint"
        if self.state() == State.HOLD and self.rng.random() < 0.6:
            self.do_move()
        else:
            self.run(int(self.rng.integers(1, 3 * self.link_timeout)))

    def _reset(self, home: bool) -> None:
        """A reset: natively a new board process (reading ``pose`` at boot); emulated, with
        the arm put back a new power-up, with it elsewhere the chip's external reset."""
        pose = self.t.reset_pose(home, self.q_meas())
        self.begin("reset_home" if home else "reset_elsewhere", pose=pose,
                   state=self.state())
        if self.native or home:
            self.boot(pose)
            return
        assert isinstance(self.t, SimavrTarget)
        self.t.reset()
        self.run(1, keep_alive=False)
        self.boot_index += 1
        self.link.wait(lambda m: isinstance(m, Banner) and m.session == 0, "boot BANNER",
                       self._tries())
        self._reset_link_state()
        self.excuse = "the board's zero is not the arm's"
        self.handshake()
        rows = self.run(5)
        for _ in range(10):  # the rows wait until the board's frame has settled
            if np.any(rows["state"] != State.LIMP):
                break
            rows = np.concatenate([rows, self.run(5)])
        self._check_boot(rows)

    def do_reset_home(self) -> None:
        self._reset(True)

    def do_reset_elsewhere(self) -> None:
        self._reset(False)


# ----------------------------------------------------------------------------- running


def run_fuzz(models: Sequence[ArmModel], target: str = "native", sequences: int = 4,
             steps: int = 20, seed: int = 1, kinds: dict[str, float] | None = None,
             tick_budget: int | None = None,
             progress: Callable[[str], None] | None = None) -> Report:
    """Fuzz each model's board for ``sequences`` sequences of ``steps`` inputs each (a
    sequence ends early once it ran ``tick_budget`` ticks).

    ``target``: ``native`` (the ASan/UBSan board program) or ``simavr`` (the real ELF with
    the plant at the pins: shorter pieces and moves, no blocked joints). The generator's seed
    is made of ``seed`` and the model's and sequence's index, so one seed reproduces the
    run (exactly natively, where ticks run only when the fuzz asks). Returns the
    :class:`Report` of all of them."""
    say = progress or (lambda _m: None)
    report = Report(target)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="armloop-fuzz-") as tmp:
        for mi, model in enumerate(models):
            report.arms.append(model.name)
            k = dict(kinds or KINDS)
            if target == "native":
                tgt: NativeTarget | SimavrTarget = NativeTarget(model, Path(tmp))
                cap, span = 600, 1.0
            else:
                tgt = SimavrTarget(model)
                k["block"] = 0.0
                cap, span = 150, 0.35
            try:
                for s in range(sequences):
                    fz = Fuzzer(tgt, model, seed * 1_000_003 + mi * 1009 + s, report, k, cap,
                                span, tick_budget)
                    fz.sequence = s
                    say(f"{target} {model.name}: sequence {s + 1}/{sequences}")
                    try:
                        fz.run_sequence(steps)
                    except FuzzError as exc:
                        report.target_errors.append(f"{model.name} sequence {s}: {exc}")
                    report.sequences += 1
                    name = model.name
                    old = report.worst_overshoot.get(name, [-math.inf] * model.n)
                    report.worst_overshoot[name] = [round(float(max(a, b)), 3) for a, b in
                                                    zip(old, fz.worst_overshoot, strict=True)]
                    report.unfit[name] = [j for j, ok in enumerate(fz.bounds.fit) if not ok]
            finally:
                tgt.close()
                report.target_errors += tgt.stderr
                report.isr_worst_cycles = max(report.isr_worst_cycles,
                                              getattr(tgt, "worst_tick_cycles", 0))
    report.wall_s = time.perf_counter() - t0
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m armloop.hil.fuzz``: a fuzz run; the report as JSON on stdout, progress
    on stderr, exit 1 on a violation or a target error."""
    ap = argparse.ArgumentParser(prog="python -m armloop.hil.fuzz",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--arm", action="append", default=[],
                    help="an ARM.toml (repeatable; default the seed arm)")
    ap.add_argument("--target", choices=("native", "simavr"), default="native")
    ap.add_argument("--sequences", type=int, default=4, help="per arm")
    ap.add_argument("--steps", type=int, default=20, help="inputs per sequence")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tick-budget", type=int, default=None,
                    help="end a sequence once it ran this many ticks")
    args = ap.parse_args(argv)
    arms = [load_model(a) for a in args.arm] or [load_model(example("seed_arm"))]
    rep = run_fuzz(arms, args.target, args.sequences, args.steps, args.seed,
                   tick_budget=args.tick_budget,
                   progress=lambda m: print(m, file=sys.stderr, flush=True))
    print(json.dumps(rep.as_dict(), indent=1, default=str))
    return 1 if rep.violations or rep.target_errors else 0


__all__ = [
    "Bounds",
    "FrameLink",
    "FuzzError",
    "Fuzzer",
    "Gate",
    "Input",
    "KINDS",
    "NativeTarget",
    "QUEUE_FULL",
    "RawPiece",
    "Report",
    "SimavrTarget",
    "Violation",
    "check_ticks",
    "expected_clear",
    "expected_start",
    "fuzz_watches",
    "piece_frames",
    "row_dtype",
    "run_fuzz",
    "wired",
]

if __name__ == "__main__":
    sys.exit(main())
