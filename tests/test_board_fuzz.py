"""The board fuzz: random and adversarial inputs through the real link, every tick checked.

:mod:`armloop.hil.fuzz` feeds a board planned moves, random and malformed pieces, pieces
that run at speed toward a limit until only the stop saves them, STOP, ESTOP, LIMP and
CLEAR_FAULT at random times, link silence, a new session mid-move, blocked joints and
resets, and checks at every tick what the board promises (docs/safety.md, "Fuzzing the
board"): setpoints and held poses never outside the position limits, ``|qd_des|`` within
the velocity clamp, torque and duty within their limits, the arm within the limits plus a
margin, LIMP only when commanded, an ESTOP holding the commanded pose, CLEAR_FAULT
recovering a latched fault, a run starting at rest and its setpoints smooth, and every
PIECE answer equal to the host-side reference (the link layer's slot rules and
``armloop.codegen.envelope.check_joint``).

**The arm's margin past a limit** (:class:`armloop.hil.fuzz.Bounds`). The board never
commands a position beyond a limit: the setpoint clamp is exact and checked as such. But
the envelope accepts a state from which a stop at ``a_max`` ends up to ``slack8`` past the
limit (two ticks of the velocity bound plus an eighth of the deceleration: 7 counts, 0.62°
on the seed arm; 63 counts, 2.8° on a generated arm at 100 Hz and 2.1 rad/s): the clamp
halts the setpoint at the limit, and an arm braking at ``a_max`` from the speed it has
there runs on for that distance. Its following error when the clamp engages and the
encoder's half count come on top:

* natively the plant is the previous setpoint read back in whole counts (a blocked joint
  stays where it was, inside): it halts with the setpoint, margin **one count**;
* on simavr the arm is the model's dynamics at the pins. The board bounds its following
  error only through its drive watch (TRACKING beyond ``error_q8`` = ``torque_limit /
  (2 kp)``, 8 counts .. 10°, for 0.1 s), so the honest margin is **one count plus the
  braking slack plus the drive watch's following-error bound** (seed arm: 1 + 7.0 + 113.8
  counts, 10.7°), for a drive that can brake at ``a_max`` (where the torque limit does not
  cover it, the joint is reported, not checked); the worst overshoot measured is reported
  beside it.

``ARMLOOP_FUZZ_N`` (default 1) multiplies the sequences: ``ARMLOOP_FUZZ_N=10 pytest
tests/test_board_fuzz.py -s`` is the larger run whose figures docs/safety.md quotes.
"""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from armloop.codegen.envelope import Envelope
from armloop.codegen.pieces_fixed import FixedPiece, fd_diffs_over_ticks, quantize_trajectory
from armloop.hil import fuzz
from armloop.hil.fuzz import (
    KINDS,
    QUEUE_FULL,
    Bounds,
    Fuzzer,
    Gate,
    Input,
    NativeTarget,
    RawPiece,
    Report,
    SimavrTarget,
    check_ticks,
    piece_frames,
    row_dtype,
    run_fuzz,
)
from armloop.host.link.messages import AckStatus, ClearFault, FaultCode, Start, State
from armloop.host.model.arm import ArmModel, load_model
from armloop.host.model.dynamics import gravity_torque, mass_matrix
from armloop.host.model.trajectory.planner import plan_move
from tests.support import SEED_ARM, generated_arm

FUZZ_N = max(1, int(os.environ.get("ARMLOOP_FUZZ_N", "1")))
SEED = load_model(SEED_ARM)


def native_arms() -> list[ArmModel]:
    """The seed arm and two generated ones unlike it: four joints at 500 Hz with two
    potentiometers and a two-slot queue; three joints at 500 Hz, a 12-bit potentiometer
    and encoders of 8 and 10 bits. The larger run adds more, among them an arm whose
    drive cannot hold it everywhere (its drive watch may then latch on its own)."""
    arms = [SEED, generated_arm(0), generated_arm(13)]
    if FUZZ_N > 1:
        arms += [generated_arm(s) for s in (5, 1, 2, 3, 8, 9)] + [weak_arm()]
    return arms


def _summary(rep: Report) -> str:
    d = rep.as_dict()
    d.pop("violation_examples")
    return json.dumps(d, default=str)


def _explain(rep: Report) -> str:
    lines = [f"{sum(rep.violation_counts.values())} violations: {dict(rep.violation_counts)}"]
    for v in rep.violations[:12]:
        lines.append(json.dumps(v.as_dict(), default=str)[:1500])
    return "\n".join(lines + rep.target_errors[:5])


# ----------------------------------------------------------------------------- the fuzz


@pytest.mark.native
def test_the_native_board_keeps_its_promises_under_fuzz():
    """The ASan/UBSan board program on a pty, ticks on the fuzz's word: every invariant at
    every tick, every answer equal to the reference, no sanitizer report."""
    rep = run_fuzz(native_arms(), "native", sequences=3 * FUZZ_N, steps=35, seed=1)
    print("\nnative fuzz:", _summary(rep))
    assert not rep.target_errors, rep.target_errors
    assert not rep.violations, _explain(rep)
    # what it tried: every kind of input, every refusal, the faults it provoked
    assert set(KINDS) <= set(rep.inputs), rep.inputs
    assert {"OK", "LIMIT", "SPEED", "ACCEL", "DISCONTINUOUS", "BAD_PIECE", "BAD_MESSAGE",
            "QUEUE_FULL"} <= set(rep.answers), rep.answers
    assert {"UNDERRUN", "LINK_LOSS", "ESTOP"} <= set(rep.faults), rep.faults
    assert {"TRACKING", "STUCK"} & set(rep.faults), rep.faults
    assert rep.commands["START OK"] and rep.commands["CLEAR_FAULT OK"]
    assert rep.ticks > 10_000 * FUZZ_N
    assert all(v <= 1.0 for per in rep.worst_overshoot.values() for v in per), \
        rep.worst_overshoot


@pytest.mark.native
def test_a_seed_is_a_run():
    """Ticks run only when the fuzz asks: the same seed gives the same run, answer for
    answer and tick for tick."""
    a = run_fuzz([SEED], "native", sequences=1, steps=12, seed=77)
    b = run_fuzz([SEED], "native", sequences=1, steps=12, seed=77)
    for name in ("inputs", "answers", "commands", "faults", "ticks", "worst_overshoot"):
        assert getattr(a, name) == getattr(b, name), name
    assert a.digest.hexdigest() == b.digest.hexdigest()  # every value of every tick


def simavr_arms() -> list[ArmModel]:
    """The seed arm; the larger run adds generated arms that can follow their setpoints
    (``fit_joints``: a drive that brakes at a_max, a stable loop at the rate): one joint at
    100 Hz, two joints at 400 Hz and at 1 kHz."""
    return [SEED] + ([generated_arm(s) for s in (31, 1, 18)] if FUZZ_N > 1 else [])


def weak_arm() -> ArmModel:
    """A generated two-joint arm whose shoulder's torque limit is 1/1.2 of what braking
    at a_max needs at the straight horizontal pose, gravity against it and its drag at
    v_max (the generator sizes every drive to brake)."""
    m = generated_arm(1, 2)
    j = m.joints[0]
    zero = np.zeros(m.n)
    need = float((np.abs(mass_matrix(m, zero)) @ m.a_max + np.abs(gravity_torque(m, zero)))[0]
                 + j.drive.viscous * j.limits.v_max)
    weak = dataclasses.replace(j, drive=dataclasses.replace(j.drive, torque_limit=need / 1.2),
                               gains=dataclasses.replace(j.gains, i_limit=min(
                                   j.gains.i_limit, need / 1.2)))
    return dataclasses.replace(m, joints=(weak, *m.joints[1:]))


def unstable_arm() -> ArmModel:
    """A generated one-joint arm at 100 Hz with its Kp raised 30-fold: unstable there."""
    m = generated_arm(4, 1)
    j = m.joints[0]
    return dataclasses.replace(m, joints=(dataclasses.replace(
        j, gains=dataclasses.replace(j.gains, kp=30 * j.gains.kp)),))


@pytest.mark.simavr
def test_the_avr_firmware_keeps_its_promises_under_fuzz():
    """The real ELF on the emulated Uno with the arm at its pins: fewer, shorter sequences
    (the plant and the chip cost milliseconds a tick), the same invariants, and the drive
    watch quiet on an arm that follows (``healthy_watch``)."""
    rep = run_fuzz(simavr_arms(), "simavr", sequences=FUZZ_N, steps=40, seed=3,
                   tick_budget=1200)
    print("\nsimavr fuzz:", _summary(rep))
    assert not rep.target_errors, rep.target_errors
    assert not rep.violations, _explain(rep)
    assert rep.answers["OK"] and len(rep.answers) >= 3, rep.answers
    assert sum(rep.faults.values()) >= 1 and rep.commands["CLEAR_FAULT OK"] >= 1
    assert rep.ticks >= 1000 * FUZZ_N
    assert not any(rep.unfit.values()), rep.unfit  # every arm here can follow
    margin = [m / 256 for m in Bounds.of(SEED, "physical").margin_q8]
    assert all(v <= m for v, m in zip(rep.worst_overshoot["seed-arm"], margin, strict=True))


# ----------------------------------------------------------------------------- regressions


def _orphan(fz: Fuzzer) -> list[int]:
    """A slow host loads a continuation while the piece it continues runs out: the first
    frame of a two-frame slot (degree 3: one joint per frame) while a constant-velocity
    first piece runs, the second after the board underran and flushed the queue. The
    answers: the first piece, START, the slot's two frames."""
    hold = fz.hold_q8()
    env = Envelope.of(fz.model)
    e = env.joints[0]
    v = e.cont_v << e.v_shift  # as fast as a first piece may start
    d_a = [[h << 32, 0] for h in hold]
    d_a[0][1] = v
    a = FixedPiece(0, 100, 1, tuple(map(tuple, d_a)))
    fz._slot_diffs = []
    out = fz.send_pieces(piece_frames(a, False))
    out.append(fz.command(Start(), AckStatus.OK, "START").status)
    fz.run(20)
    ends = [fd_diffs_over_ticks(d, a.ticks)[:, -1] for d in d_a]
    b = FixedPiece(100, 50, 3, tuple((int(s[0]), int(s[1]), 0, 0) for s in ends))
    frames = piece_frames(b, True)
    assert len(frames) == 2
    fz._slot_diffs = [tuple(d) for d in frames[0].diffs]
    out.append(fz.piece(frames[0]))
    fz.until_rest(400)  # the first piece ends: underrun, stop, flush
    assert fz.fault() == FaultCode.UNDERRUN
    fz._slot_diffs += [tuple(d) for d in frames[1].diffs]
    out.append(fz.piece(frames[1]))
    fz.command(ClearFault(FaultCode.UNDERRUN), AckStatus.OK, "CLEAR_FAULT")
    fz.run(2)
    assert int(fz.last_row["queue_used"]) == 0  # nothing left to START from speed
    return out


def _orphan_on(target) -> tuple[list[int], Report]:
    rep = Report(target.name)
    fz = Fuzzer(target, SEED, 5, rep)
    fz.begin("orphan")
    try:
        fz.boot()
        out = _orphan(fz)
        fz._check_all()
    finally:
        target.close()
    return out, rep


@pytest.mark.native
def test_a_continuation_whose_piece_ran_out_is_refused_natively(tmp_path):
    """A continuation checked while its predecessor ran, committed after the board
    underran, would have begun the next move at the old one's speed after CLEAR_FAULT and
    START (found by the fuzz: ``start_at_rest``). The board refuses it DISCONTINUOUS, as the
    reference does."""
    out, rep = _orphan_on(NativeTarget(SEED, tmp_path))
    assert out == [AckStatus.OK, AckStatus.OK, AckStatus.OK, AckStatus.DISCONTINUOUS]
    assert not rep.violations, _explain(rep)


@pytest.mark.simavr
def test_a_continuation_whose_piece_ran_out_is_refused_on_the_avr():
    out, rep = _orphan_on(SimavrTarget(SEED))
    assert out == [AckStatus.OK, AckStatus.OK, AckStatus.OK, AckStatus.DISCONTINUOUS]
    assert not rep.violations, _explain(rep)


# ----------------------------------------------------------------------------- the checks


def test_the_reference_gate_follows_the_link_layer_rules():
    """The host-side reference of the board's answers, without a board: a planned move's
    frames are accepted slot by slot, a full queue is refused without a status, a frame
    of a later joint without its slot is DISCONTINUOUS, a difference past its width is
    BAD_PIECE before anything else, and a continuation whose predecessor left the queue is
    DISCONTINUOUS at its last frame."""
    gate = Gate(SEED, 16)
    mv = plan_move(SEED, np.zeros(2), np.radians([40.0, -20.0]), profile="scurve")
    pieces = quantize_trajectory(mv.trajectory, SEED.joints[0].encoder.counts / (2 * np.pi),
                                 SEED.control.rate_hz)
    used = 0
    for i, p in enumerate(pieces):
        for f in piece_frames(p, i == len(pieces) - 1):
            d = gate.answer(f, used)
            assert d.status == AckStatus.OK
            used += gate.settle(f, used, d.status, d)
    assert used == len(pieces) and not gate.have_prev
    f = piece_frames(pieces[0], False)
    assert gate.answer(f[0], 16).status == QUEUE_FULL
    assert gate.answer(f[1], 0).status == AckStatus.DISCONTINUOUS
    w = gate.widths[2]
    wide = dataclasses.replace(f[1], diffs=((0, 0, 0, 1 << (8 * w - 1)),))
    assert gate.answer(wide, 0) == fuzz.Decision(AckStatus.BAD_PIECE, True)
    # a continuation: its slot opened with the first piece queued, closed after a flush
    gate.reset()
    for fr in piece_frames(pieces[0], False):
        d = gate.answer(fr, 0)
        gate.settle(fr, 0, d.status, d)
    nxt = piece_frames(pieces[1], False)
    d = gate.answer(nxt[0], 1)
    assert d.status == AckStatus.OK and gate.continues(1)
    gate.settle(nxt[0], 1, d.status, d)
    assert gate.answer(nxt[1], 1).status == AckStatus.OK
    assert gate.answer(nxt[1], 0).status == AckStatus.DISCONTINUOUS


def test_the_tick_checks_name_the_input_that_broke_them():
    """Each per-tick invariant flags a tick that breaks it, with the input being fed."""
    b = Bounds.of(SEED, "ideal")
    n = SEED.n
    rows = np.zeros(12, dtype=row_dtype(n))
    rows["state"] = State.HOLD
    rows["tick"] = np.arange(12)
    rows["q_des"][1, 0] = b.hi8[0] + 1                     # setpoint
    rows["qd_des"][2, 1] = -b.qd[1] - 1                    # velocity
    rows["torque"][3, 0] = b.torque[0] + 1                 # torque
    rows["duty"][4, 1] = -b.pwm_top - 1                    # duty
    rows["hold_q8"][5, 0] = b.lo8[0] - 1                   # hold
    rows["plant_hi8"][6, 1] = b.hi8[1] + b.margin_q8[1] + 1  # plant
    rows["state"][7] = State.LIMP                          # no_limp
    rows["state"][8:11] = [State.HOLD, State.RUN, State.RUN]  # start_at_rest
    rows["q_des"][10, 0] = b.rest_q8[0] + 1
    owner = np.array([0] * 6 + [1] * 6)
    inputs = [Input("move", 0, 0, {"q1": [1.0, 0.0]}), Input("random", 0, 1)]
    rep = Report("test")

    def describe(i):
        return inputs[i].as_dict(), []

    check_ticks(rows, b, owner, np.zeros(12, dtype=bool), describe, rep)
    got = {(v.invariant, v.tick, v.input["kind"]) for v in rep.violations}
    assert got == {("setpoint", 1, "move"), ("velocity", 2, "move"), ("torque", 3, "move"),
                   ("duty", 4, "move"), ("hold", 5, "move"), ("plant", 6, "random"),
                   ("no_limp", 7, "random"), ("start_at_rest", 9, "random")}
    rows["state"][7] = State.HOLD
    rows["state"][3:6] = State.RUN
    rows["q_des"][3:6, 1] = [0, 0, 2 * b.smooth_q8[1]]  # a jump within a run: smooth
    rep = Report("test")
    check_ticks(rows[3:7], b, owner[3:7], np.zeros(4, dtype=bool), describe, rep)
    assert ("smooth", 4) in {(v.invariant, v.tick) for v in rep.violations}


@pytest.mark.native
def test_a_board_outside_tighter_limits_is_caught(tmp_path):
    """The checks are not vacuous: told the limits are a count tighter than the board's,
    the fuzz reports the board's setpoints at its own limits, naming the input, its seed
    and the inputs before it."""
    rep = Report("native")
    fz = Fuzzer(NativeTarget(SEED, tmp_path), SEED, 11, rep, {"brake": 1.0})
    b = fz.bounds
    fz.bounds = dataclasses.replace(b, lo8=tuple(x + 256 for x in b.lo8),
                                    hi8=tuple(x - 256 for x in b.hi8))
    try:
        fz.run_sequence(4)
    finally:
        fz.t.close()
    hits = [v for v in rep.violations if v.invariant == "setpoint"]
    assert hits, rep.violation_counts
    assert hits[0].input["seed"] == 11 and hits[0].input["kind"] == "brake"
    assert "joint" in hits[0].input and hits[0].before


def test_an_arm_that_cannot_follow_is_told_apart():
    """The arm's margin holds for an arm that can follow: the seed arm and generated arms
    can; a generated arm whose shoulder needs 1.2 times its torque limit to brake at a_max
    cannot, nor one whose loop is unstable at its 100 Hz."""
    assert fuzz.fit_joints(SEED) == (True, True) == Bounds.of(SEED).fit
    assert all(all(fuzz.fit_joints(generated_arm(s))) for s in range(8))
    assert fuzz.braking_drives(weak_arm()) == (False, True)
    assert fuzz.fit_joints(unstable_arm()) == (False,)
    assert fuzz.braking_drives(unstable_arm()) == (True,)
    b = Bounds.of(SEED, "physical")
    assert b.margin_q8 == tuple(256 + s + e for s, e in zip(b.slack8, b.error_q8, strict=True))
    assert Bounds.of(SEED, "ideal").margin_q8 == (256, 256)


def test_generated_arms_get_uno_wiring():
    arm = fuzz.wired(generated_arm(15))
    assert all(j.pins is not None and j.pins.pwm is not None for j in arm.joints)
    assert arm.joints[0].pins.analog == "A2"  # a potentiometer: an analog input


def test_raw_frames_carry_what_the_board_must_refuse():
    f = RawPiece(0, 0, 7, 0, ((1, 2),), flags=0x81, count=1, extra=3)
    p = f.payload()
    assert p[4:6] == b"\x00\x00" and p[6] == 7 and p[9] == 0x81 and len(p) == 10 + 16 + 3

