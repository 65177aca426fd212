"""The firmware runtime on the emulated ATmega328P (simavr): boot, tick rate, boot
hold with gravity feed-forward, sensors, moves bit-exact against the integer
reference, stop / estop / limp / underrun, and the control tick's cycles."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from armloop.codegen.firmware_build import check_isr_code, isr_findings
from armloop.codegen.pieces_fixed import evaluate_ticks
from armloop.codegen.quantize import gravity_coefficients, quantize
from armloop.codegen.runtime_ref import Runtime
from armloop.hil.cycles import F_CPU
from armloop.hil.runtime_sim import (
    bench_model,
    build_probe,
    measure_isr,
    poly_move,
    run_probe,
    without_arm,
)
from armloop.host.model.arm import Pins, load_model, model_from_dict
from tests.support import SEED_ARM

# data-space addresses on the ATmega328P
OCR0A, OCR0B, PORTB, PORTD = 0x47, 0x48, 0x25, 0x2B


@pytest.fixture(scope="module")
def seed():
    return without_arm(load_model(SEED_ARM))  # the probe runs with no arm at the pins


def _gravity_nm(model, q):
    """Float gravity torque of each joint at pose q (rad), from the same G_m as codegen."""
    g = gravity_coefficients(model)
    phi = np.cumsum(q)
    return [sum(g[m] * math.cos(phi[m]) for m in range(k, model.n)) for k in range(model.n)]


@pytest.mark.simavr
def test_boot_ticks_at_the_model_rate(seed):
    ticks = 30
    fw = build_probe(seed, ticks)
    r, rec = run_probe(fw, seed.n, 1.0)
    period = F_CPU / seed.control.rate_hz  # 80000 cycles at 200 Hz
    assert rec.status.tick == ticks
    # tick N is due N periods after Timer1 starts; boot and the final report add < 1 period
    assert ticks * period <= r.cycles < (ticks + 1) * period
    assert r.spans[1].count in (ticks, ticks + 1)
    assert rec.status.overruns == 0
    assert rec.status.reset_cause & 0x01  # power-on reset seen (simavr sets PORF)


@pytest.mark.simavr
def test_tick_rate_at_1khz():
    model = without_arm(bench_model(1, 1000.0))
    fw = build_probe(model, 200)
    r, rec = run_probe(fw, 1, 1.0)
    assert 200 * 16000 <= r.cycles < 201 * 16000


@pytest.mark.simavr
def test_boot_holds_the_measured_pose_with_gravity(seed):
    """Quadrature counts start at 0: shoulder horizontal, elbow straight, the worst load."""
    fw = build_probe(seed, 20)
    r, rec = run_probe(fw, seed.n, 1.0, peek=[OCR0A, OCR0B, PORTB, PORTD])
    st = rec.status
    assert st.state == "HOLD" and st.fault == 0
    assert st.q_meas == (0, 0) and st.setpoint_q8 == (0, 0)
    f = quantize(seed)
    want = _gravity_nm(seed, [0.0, 0.0])
    for k in range(seed.n):
        tau = st.torque[k] / 2**f.torque_bits
        # table cosine error 6.3e-5 of G plus one torque LSB per link
        assert tau == pytest.approx(want[k], abs=1e-3)
        duty = want[k] / seed.joints[k].motor.stall_torque * 255
        assert abs(st.duty[k] - duty) <= 1.0
    # the pins: shoulder PWM on OC0B, elbow on OC0A; direction high for positive duty
    assert r.peeks[OCR0B] == abs(st.duty[0]) and r.peeks[OCR0A] == abs(st.duty[1])
    assert bool(r.peeks[PORTD] & 0x80) == (st.duty[0] >= 0)
    assert bool(r.peeks[PORTB] & 0x01) == (st.duty[1] >= 0)


@pytest.mark.simavr
def test_boot_holds_a_potentiometer_pose(seed):
    """Elbow on a 10-bit potentiometer at A2 reading 640: 128 counts = 45 degrees."""
    elbow = seed.joints[1]
    elbow = dataclasses.replace(
        elbow, encoder=dataclasses.replace(elbow.encoder, kind="potentiometer", bits=10),
        pins=Pins(analog="A2", pwm=6, dir=8))
    model = dataclasses.replace(seed, joints=(seed.joints[0], elbow))
    fw = build_probe(model, 20)
    # simavr converts mV * 1023 / AVcc: 3129 mV -> 640
    _, rec = run_probe(fw, 2, 1.0, adc={2: 3129})
    st = rec.status
    assert st.state == "HOLD"
    assert st.q_meas == (0, 128)
    assert st.setpoint_q8 == (0, 128 * 256)
    f = quantize(model)
    want = _gravity_nm(model, [0.0, math.pi / 4])
    for k in range(2):
        assert st.torque[k] / 2**f.torque_bits == pytest.approx(want[k], abs=1e-3)


@pytest.mark.simavr
def test_quadrature_decoding(seed):
    """Pin-change decoding: 100 steps forward on the shoulder, 37 back on the elbow."""
    fw = build_probe(seed, 12)
    # shoulder A/B = PD2/PD4, elbow A/B = PC0/PC1; a step every 1000 cycles after boot
    _, rec = run_probe(fw, 2, 1.0, quad=[("D", 2, 4, 100, 1000, 50_000),
                                         ("C", 0, 1, -37, 1500, 60_000)])
    assert rec.status.q_meas == (100, -37)
    assert rec.status.encoder_errors == 0
    assert rec.status.fault == 0


@pytest.mark.simavr
def test_quadrature_edges_too_fast_are_counted_and_latch_a_fault(seed):
    """An edge every 300 cycles is followed exactly; every 200, edges are missed, and
    each missed edge shows as an invalid transition: counted, fault ENCODER (7)."""
    fw = build_probe(seed, 12)
    _, ok = run_probe(fw, 2, 1.0, quad=[("D", 2, 4, 1000, 300, 100_000)])
    assert ok.status.q_meas[0] == 1000 and ok.status.encoder_errors == 0
    _, bad = run_probe(fw, 2, 1.0, quad=[("D", 2, 4, 1000, 200, 100_000)])
    assert bad.status.encoder_errors > 0 and bad.status.fault == 7
    assert bad.status.state == "FAULT" and any(d != 0 for d in bad.status.duty)


def _reference_q8(move):
    d0 = evaluate_ticks(move)
    return (d0 >> 32).astype(np.int64)


@pytest.mark.simavr
def test_move_setpoints_equal_the_integer_reference(seed):
    move = poly_move(seed, [0.6, -0.8], 1.5, degree=5)
    total = sum(p.ticks for p in move)
    fw = build_probe(seed, total + 20, move, trace=True)
    _, rec = run_probe(fw, 2, 3.0)
    assert rec.start_result == 0
    ref = _reference_q8(move)
    run = [(traj, sp) for _, state, traj, sp in rec.trace if state == "RUN"]
    assert len(run) >= total - 2  # at 200 Hz the probe sees every tick
    for traj, sp in run:
        assert sp == tuple(ref[traj - 1]), traj
    st = rec.status
    assert st.state == "HOLD" and st.fault == 0 and st.queue_used == 0
    assert st.setpoint_q8 == tuple(ref[-1])


@pytest.mark.simavr
def test_move_setpoints_are_clamped_into_the_position_limits():
    """A move past both limits (joint 0 up, joint 1 down): the setpoints follow the
    reference and stop at the limits in Q8 counts (RT_CLAMP_SETPOINTS), both ways."""
    model = without_arm(bench_model(2, 200.0))
    move = poly_move(model, [3.2, -3.2], 1.0, degree=5)  # the limits are +-150 deg
    total = sum(p.ticks for p in move)
    fw = build_probe(model, total + 20, move, trace=True)
    _, rec = run_probe(fw, 2, 3.0)
    assert rec.start_result == 0
    lims = Runtime(model).clamp
    ref = _reference_q8(move)
    run = [(traj, sp) for _, state, traj, sp in rec.trace if state == "RUN"]
    assert len(run) >= total - 2
    hit = [0, 0]
    for traj, sp in run:
        want = tuple(int(min(max(int(r), lo), hi)) for r, (lo, hi) in zip(ref[traj - 1], lims,
                                                                            strict=True))
        assert sp == want, traj
        hit[0] += sp[0] == lims[0][1]
        hit[1] += sp[1] == lims[1][0]
    assert min(hit) > 10


def _fd_model(bits: int, rate_hz: float, v_max: float, a_max: float, joints: int):
    """A bench-like arm whose desired-motion formats give other shifts."""
    joint = {
        "link": {"length": 0.15, "mass": 0.1},
        "limits": {"position_min_deg": -150.0, "position_max_deg": 150.0, "v_max": v_max,
                   "a_max": a_max, "j_max": 20.0},
        "drive": {"inertia": 0.02, "viscous": 0.05, "torque_limit": 8.0},
        "encoder": {"kind": "quadrature", "bits": bits},
        "gains": {"kp": 20.0, "ki": 40.0, "kd": 1.0, "i_limit": 3.0},
        "homing": {"method": "rest"},
    }
    return model_from_dict({"name": "fd-shapes", "tip": {"gripper_mass": 0.05},
                            "control": {"rate_hz": rate_hz},
                            "joint": [dict(joint, name=f"j{i}") for i in range(joints)]})


# Five joints, the most whose queue and per-joint state fit the Uno's 2 KiB with the drive
# watch (six need the Mega, which the rig does not emulate); the pass loops over joints the same
# way for any count.
FD_SHAPES = [(12, 1000.0, 2.0, 4.0, 5), (8, 1000.0, 0.01, 0.01, 5), (12, 100.0, 0.2, 4.0, 3),
             (20, 100.0, 0.2, 4.0, 1)]


def _fd_shifts(model):
    f = quantize(model)
    return 40 - f.velocity_bits, 40 - f.accel_bits


def test_piece_pass_shapes_cover_several_shifts():
    shifts = {_fd_shifts(_fd_model(*shape)) for shape in FD_SHAPES}
    assert len(shifts) >= 3 and any(40 in s for s in shifts)
    assert all(s % 8 == 0 and 0 <= s <= 40 for pair in shifts for s in pair)


@pytest.mark.simavr
@pytest.mark.parametrize("shape", FD_SHAPES)
def test_piece_pass_equals_the_c_expressions(shape):
    """rt_fd_step (fd_step.h) on the chip, for every degree and random differences (those
    past the degree too): qd = (int32_t)(D1 >> QD_SHIFT), qdd = (int32_t)(D2 >> QDD_SHIFT),
    q = (int32_t)(D0 >> 32), then D[i] += D[i+1] for i < degree, D1..D5 the signed
    numbers in their low RT_FD_BYTES_k bytes. The chained pass neither reads nor writes
    the bytes above (random here, unchanged after the steps); the pass of the other
    shifts keeps them the sign. The arms give several shift pairs and widths, one with a
    shift of 40 (no chained pass there: rt_fd_bits per joint)."""
    import struct

    from armloop.codegen.firmware_build import FIRMWARE_TEST, build_firmware
    from armloop.codegen.pieces_fixed import fd_widths
    from armloop.hil.runtime_sim import run

    model = _fd_model(*shape)
    n = model.n
    sh_qd, sh_qdd = _fd_shifts(model)
    chained = sh_qd <= 32 and sh_qdd <= 32  # fd_step.h: RT_FD_STEP_ASM
    widths = (8, *fd_widths(model))
    fw = build_firmware(model, "uno", extra_sources=[FIRMWARE_TEST / "fd_step_probe.c"],
                        name="fd-step-probe", link=False)
    r = run(fw.elf, 2 * F_CPU)
    assert r.status == "done", r.status
    u, pos, trials = r.uart, 0, 0

    def signed(v, bits):
        v &= (1 << bits) - 1
        return v - (1 << bits) if v >> (bits - 1) else v

    def value(raw, k):  # Dk as the firmware reads it: its low W_k bytes
        return signed(raw, 8 * widths[k])

    def above(raw, k):  # the bytes of the slot past W_k
        return raw >> (8 * widths[k])

    while u[pos:pos + 1] == b"P":
        pos += 1
        deg, d, raw0 = [], [], []
        for _ in range(n):
            deg.append(u[pos])
            raw = struct.unpack_from("<6Q", u, pos + 1)
            raw0.append(raw)
            d.append([value(v, k) for k, v in enumerate(raw)])
            pos += 49
        for _ in range(3):
            got = struct.unpack_from(f"<{3 * n}i", u, pos)
            pos += 12 * n
            want = ([signed(d[j][0] >> 32, 32) for j in range(n)]
                    + [signed(d[j][1] >> sh_qd, 32) for j in range(n)]
                    + [signed(d[j][2] >> sh_qdd, 32) for j in range(n)])
            assert list(got) == want, (deg, trials)
            for j in range(n):
                for i in range(deg[j]):
                    d[j][i] = signed(d[j][i] + d[j][i + 1], 64)
                    assert value(d[j][i], i) == d[j][i]  # the probe keeps within the widths
        for j in range(n):
            raw = struct.unpack_from("<6Q", u, pos)
            assert [value(v, k) for k, v in enumerate(raw)] == d[j], (deg, trials)
            for k in range(1, 6):
                if chained:  # untouched
                    assert above(raw[k], k) == above(raw0[j][k], k), (deg, trials, k)
                else:  # all 8 bytes added: the sign
                    assert signed(raw[k], 64) == d[j][k], (deg, trials, k)
            pos += 48
        trials += 1
    assert u[pos:pos + 1] == b"E" and trials == 12


@pytest.mark.simavr
def test_stop_decelerates_to_rest_and_holds(seed):
    move = poly_move(seed, [0.8, 0.8], 2.0, degree=5)
    fw = build_probe(seed, 300, move, trace=True, defines={"PROBE_STOP_AT": 150})
    _, rec = run_probe(fw, 2, 3.0)
    states = [s for _, s, _, _ in rec.trace]
    assert "STOPPING" in states
    stopping = [sp for _, s, _, sp in rec.trace if s == "STOPPING"]
    # the joints keep moving forward while stopping, never back
    for k in range(2):
        seq = [sp[k] for sp in stopping]
        assert all(b >= a for a, b in zip(seq, seq[1:], strict=False))
    st = rec.status
    assert st.state == "HOLD" and st.fault == 0 and st.queue_used == 0
    ref = _reference_q8(move)
    assert all(st.setpoint_q8[k] < ref[-1][k] for k in range(2))  # stopped short of the end
    held = [sp for _, s, _, sp in rec.trace if s == "HOLD"][-5:]
    assert all(sp == st.setpoint_q8 for sp in held)
    # v at the stop over a_max, at 200 Hz: the stop takes a few ticks, not the rest of the move
    assert len(stopping) < 0.5 * 200


@pytest.mark.simavr
def test_stop_of_two_moving_joints_matches_the_prediction(seed):
    """STOP in the tip line (both joints moving, at rest at different ticks): every
    tick's setpoint, duty and state as codegen/runtime_ref.py has them (the stop pieces are
    stepped by one rt_fd_step pass, a joint at rest as a piece that holds)."""
    from armloop.hil.moves import task_line
    from armloop.hil.scenarios import Scenario, run_scenario

    r = run_scenario(seed, Scenario("stop-line", "", 3.0, task_line, stop_at=0.9))
    f = r.figures
    assert r.passed, r.checks
    assert f["max_setpoint_diff_q8"] == 0 and f["max_duty_diff"] == 0
    assert f["state_mismatches"] == 0 and "STOPPING" in r.emulated.tick_state


@pytest.mark.simavr
def test_estop_holds_with_torque_and_latches(seed):
    move = poly_move(seed, [0.8, 0.8], 2.0, degree=5)
    fw = build_probe(seed, 200, move, defines={"PROBE_ESTOP_AT": 120})
    _, rec = run_probe(fw, 2, 3.0)
    st = rec.status
    assert st.state == "FAULT" and st.fault == 6 and st.queue_used == 0
    assert any(d != 0 for d in st.duty)  # holding against gravity, never limp


@pytest.mark.simavr
def test_limp_only_on_command(seed):
    fw = build_probe(seed, 40, defines={"PROBE_LIMP_AT": 20})
    r, rec = run_probe(fw, 2, 1.0, peek=[OCR0A, OCR0B])
    assert rec.status.state == "LIMP"
    assert rec.status.duty == (0, 0) and r.peeks[OCR0A] == 0 and r.peeks[OCR0B] == 0


@pytest.mark.simavr
def test_underrun_stops_and_latches(seed):
    move = poly_move(seed, [0.3, 0.3], 0.5, degree=3)
    total = sum(p.ticks for p in move)
    fw = build_probe(seed, total + 60, move, defines={"PROBE_NO_LAST": 1})
    _, rec = run_probe(fw, 2, 3.0)
    st = rec.status
    assert st.state == "FAULT" and st.fault == 1
    assert any(d != 0 for d in st.duty)


@pytest.mark.avr
def test_isr_has_no_float_division_or_allocation(seed):
    fw = build_probe(seed, 10)
    found = check_isr_code(fw.elf)
    assert "armloop_control_step" in found["reachable"]
    # the piece passes (safety_stop_step is inlined into the tick by link-time optimisation)
    assert {"run_pieces", "rt_fd_step"} <= set(found["reachable"])
    assert found["forbidden"] == [] and not found["indirect"]
    assert found["allocators"] == []


def test_isr_check_finds_what_it_must():
    listing = """
00000100 <rt_tick>:
 100:	0e 94 40 00 	call	0x200	; 0x200 <helper>
00000200 <helper>:
 200:	0e 94 00 03 	call	0x300	; 0x300 <__udivmodsi4>
 204:	0c 94 00 04 	jmp	0x400	; 0x400 <__addsf3>
00000300 <__udivmodsi4>:
 300:	08 95       	ret
00000400 <__addsf3>:
 400:	09 95       	icall
00000500 <unrelated>:
 500:	0e 94 00 06 	call	0x600	; 0x600 <__divmodhi4>
"""
    f = isr_findings(listing, {"malloc", "rt_tick"})
    assert f["reachable"] == ["__addsf3", "__udivmodsi4", "helper", "rt_tick"]
    assert f["forbidden"] == ["__addsf3", "__udivmodsi4"]
    assert f["indirect"] and f["allocators"] == ["malloc"]


def test_isr_check_reads_targets_by_address_and_drops_clone_suffixes():
    # link-time optimisation: clones get suffixes, and objdump may label a jump inside a
    # function with a linker constant of the same value
    listing = """
00000100 <rt_tick>:
 100:	0e 94 40 00 	call	0x200	; 0x200 <armloop_control_step.constprop.3>
 104:	0c 94 84 00 	jmp	0x108	; 0x108 <__EEPROM_REGION_LENGTH__>
 108:	0e 94 04 01 	call	0x208	; 0x208 <armloop_control_step.constprop.3+0x8>
00000200 <armloop_control_step.constprop.3>:
 200:	08 95       	ret
 208:	0e 94 00 03 	call	0x300	; 0x300 <__divmodhi4>
00000300 <__divmodhi4>:
 300:	08 95       	ret
"""
    f = isr_findings(listing, set())
    assert f["reachable"] == ["__divmodhi4", "armloop_control_step", "rt_tick"]
    assert f["forbidden"] == ["__divmodhi4"]


@pytest.fixture(scope="module")
def cycles():
    # three joints: the most whose queue of two slots the Uno's RAM holds beside the
    # measured stack reserve (four get one slot: a move of more than one piece underruns)
    return {n: measure_isr(n, stages=(n == 3), stop=(n == 3)) for n in (1, 2, 3)}


@pytest.mark.simavr
def test_isr_cycles_for_1_2_3_joints(cycles):
    for m in cycles.values():
        assert m["start_result"] == 0 and m["final_state"] == "HOLD"
        assert m["piece_degree"] == 5 and m["ticks"] > 1000
        assert m["overruns"] == 0
        assert m["worst_cycles"] < m["tick_cycles"]
        # the chip's own stamp starts at the compare match and stops before the epilogue
        assert 0 < m["worst_cycles"] - m["chip_worst_cycles"] < 300
        assert m["ram_bytes"] <= m["ram_budget"] and m["flash_bytes"] <= m["flash_budget"]
    worst = [cycles[n]["worst_cycles"] for n in (1, 2, 3)]
    assert worst == sorted(worst)


@pytest.mark.simavr
def test_isr_cycles_of_a_stopped_move(cycles):
    """The move stopped halfway decelerates to HOLD without an overrun; the stop's ticks
    are measured like the move's."""
    m = cycles[3]
    assert m["stop_final_state"] == "HOLD" and m["stop_overruns"] == 0
    assert m["worst_cycles"] // 2 < m["stop_worst_cycles"] < m["tick_cycles"]
    assert m["stop_cpu_share"] == round(m["stop_worst_cycles"] / m["tick_cycles"], 4)


@pytest.mark.simavr
def test_runtime_share_of_the_tick_per_joint(cycles):
    """Everything but the generated control step stays within 1,000 cycles per joint."""
    m = cycles[3]
    runtime = m["worst_cycles"] - m["stages"]["control_step"]["worst"]
    assert runtime <= 1000 * 3
