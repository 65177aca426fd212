"""Homing on the emulated Uno with the arm at its pins (hil/homing_run.py): a limit switch
driven at the chip's input pin by the plant's true angle, and a hard stop the link cannot
pass; the firmware's run equals the integer reference's tick for tick, and the count it
sets is within one encoder count of the true angle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from armloop.codegen.homing import homing
from armloop.codegen.quantize import quantize
from armloop.hil.cosim import LimitSwitch
from armloop.hil.homing_run import home_on_pins
from armloop.host.model.plant import HardStop
from tests.support import build_model

pytestmark = pytest.mark.simavr


def _homing(joint: int, **table):
    def mutate(d):
        d["joint"][joint]["homing"] = table
    return mutate


def _identical(run):
    m = run.mismatches
    assert m["max_count_diff"] == 0 and m["max_duty_diff"] == 0, m
    assert m["state_mismatches"] == 0 and m["max_setpoint_diff_q8"] == 0, m


def test_a_limit_switch_at_the_pins_homes_within_one_count():
    """The shoulder powers up at −100° (the board does not know it), its switch (pin 12,
    active low) trips at −110°: HOME at tick 5 searches toward negative angles at
    ½ count per tick and latches the count at the first tick start the pin reads low."""
    m = build_model(_homing(0, method="switch", pin=12, direction="negative",
                            position_deg=-110.0))
    h = homing(m, quantize(m))[0]
    run = home_on_pins(m, [math.radians(-100.0), 0.0], 2.0,
                       switches=[LimitSwitch(0, math.radians(-110.0), -1, 12, 0)])
    assert run.home_result == 0
    assert (run.final_state, run.final_fault, run.homed) == ("HOLD", 0, 0b11)
    _identical(run)
    # found at the first tick whose start read the pin low, after at least 10° at the
    # search's speed (|step| counts Q8 per tick)
    low = run.emulated.tick_inputs[12]
    assert run.found_tick == int(np.argmax(low == 0))
    assert run.found_tick - 5 >= math.radians(10.0) * 4096 / (2 * math.pi) * 256 / abs(h.step_q8)
    assert all(abs(e) <= 1.0 for e in run.count_error), run.count_error


def test_a_hard_stop_homes_within_one_count_and_the_torque_stays_clamped():
    """The shoulder powers up at −105°, a hard stop at −112°: the search pushes into it
    with at most its search torque and the stall (one count for the stall time) is the
    reference."""
    m = build_model(_homing(0, method="hard_stop", direction="negative",
                            position_deg=-112.0))
    h = homing(m, quantize(m))[0]
    run = home_on_pins(m, [math.radians(-105.0), 0.0], 2.0,
                       hard_stops=[HardStop(0, math.radians(-112.0), -1)])
    assert (run.final_state, run.final_fault, run.homed) == ("HOLD", 0, 0b11)
    _identical(run)
    assert all(abs(e) <= 1.0 for e in run.count_error), run.count_error
    homing_ticks = [k for k, s in enumerate(run.predicted.tick_state) if s == "HOMING"]
    duty = run.emulated.tick_duty[homing_ticks, 0]
    assert abs(duty).max() <= h.duty  # the search's duty clamp, every HOMING tick


def test_a_switch_that_never_trips_faults_homing():
    """No switch on the pin: the search runs its whole travel and latches HOMING; the
    board holds where the joint is (shortened here by a narrow range)."""
    def narrow(d):
        _homing(0, method="switch", pin=12, direction="negative", position_deg=-5.0)(d)
        d["joint"][0]["limits"]["position_min_deg"] = -6.0
        d["joint"][0]["limits"]["position_max_deg"] = 6.0
    m = build_model(narrow)
    h = homing(m, quantize(m))[0]
    seconds = (h.travel_ticks + 60) / m.control.rate_hz
    run = home_on_pins(m, [0.0, 0.0], seconds)
    assert (run.final_state, run.final_fault) == ("FAULT", 11)  # HOMING
    assert run.homed == 0b10
    _identical(run)


@pytest.mark.parametrize("reaction", ["hold", "limp"])
def test_the_estop_input_at_the_pins_latches_at_once(reaction):
    """An e-stop on pin 11 (active low), here a switch that reads pressed while the
    shoulder is above 5°; the arm powers up at 10°: the first tick latches ESTOP_INPUT,
    holding (or with every drive cut), the same in the firmware and the reference."""
    from armloop.hil.cosim import cosimulate
    from armloop.hil.prediction import predict
    from armloop.hil.runtime_sim import build_probe
    from tests.support import set_key
    m = build_model(set_key(("estop",), {"pin": 11, "reaction": reaction}))
    sw = [LimitSwitch(0, math.radians(5.0), 1, 11, 0)]
    q0 = [math.radians(10.0), 0.0]
    fw = build_probe(m, 40)
    em = cosimulate(m, fw.elf, 40, q0=q0, switches=sw)
    pr = predict(m, len(em.tick_duty), em.first_tick_cycle, em.tick_delay, q0=q0, switches=sw)
    assert (pr.status["state"], pr.status["fault"]) == ("FAULT", 12)  # ESTOP_INPUT
    assert np.array_equal(em.tick_duty, pr.tick_duty)
    if reaction == "limp":
        assert not em.tick_duty[1:].any()  # every drive cut from the latch on
    else:
        assert em.tick_duty[1:, 0].any()  # holding against gravity


@pytest.mark.parametrize("seed", [15, 9])
def test_generated_arms_home_on_a_hard_stop_within_one_count(seed):
    """One-joint generated arms (13- and 15-bit encoders at 200 Hz, unlike the seed's) wired to the
    Uno: a hard stop 2° inside the lower limit, power-up 5° above it. Seed 15 is the hard
    case: powered up at -144.9°, where gravity is 82 % of its bound, its feedforward (of
    the pose the boot count claims, 0°) and gravity both push away from the stop; with a
    lead of half the tracking bound (13.6 counts) the P term could not beat them and the
    search latched a stall 206 counts off the stop (armloop.codegen.homing.push_lead_q8)."""
    import dataclasses

    from armloop.codegen.homing import search_speed
    from armloop.host.model.arm import Homing
    from tests.support import generated_arm, on_uno_pins

    m = generated_arm(seed, joints=1)
    j = m.joints[0]
    assert j.encoder.kind == "quadrature"
    stop = j.limits.q_min + math.radians(2.0)
    j = dataclasses.replace(j, homing=Homing("hard_stop", stop, -1))
    m = on_uno_pins(dataclasses.replace(m, joints=(j,)))
    seconds = math.radians(5.0) / search_speed(m, 0) * 1.5 + j.safety.stuck_time + 0.5
    run = home_on_pins(m, [stop + math.radians(5.0)], seconds,
                       hard_stops=[HardStop(0, stop, -1)])
    assert (run.final_state, run.final_fault, run.homed) == ("HOLD", 0, 0b1)
    _identical(run)
    assert abs(run.count_error[0]) <= 1.0, run.count_error
