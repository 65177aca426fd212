"""Homing at the pins: hard stops in the plant, digital inputs driven by the rig, and limit
switches that follow the plant's angle."""

from __future__ import annotations

import math
import subprocess

import numpy as np
import pytest

from armloop.hil.cosim import CosimError, LimitSwitch, PinPlant, cosimulate
from armloop.hil.prediction import predict
from armloop.hil.rig_build import build_rig, build_test_firmware
from armloop.hil.session import elf_symbols
from armloop.hil.simavr_rig import RigOptions, SimavrRig, sensors_command
from armloop.host.model import dynamics
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plant import ArmPlant, HardStop
from tests.support import build_model, set_key

SEED = build_model()
STEPS_1S = 10_000  # plant steps of 0.1 ms


def sticky_backlash(d):
    """The seed arm with dry friction and backlash: the split motor/link state."""
    for j in d["joint"]:
        j["plant"] = {"coulomb": 0.2, "static": 0.3, "backlash_deg": 0.5}


# ----------------------------------------------------------------------------- hard stops


RIGID = (None, ("viscous",))
SPLIT = (sticky_backlash, ("viscous", "coulomb", "static", "backlash"))


@pytest.mark.parametrize("mutate, enabled, side", [(*RIGID, 1), (*RIGID, -1), (*SPLIT, -1)])
def test_pushing_into_a_hard_stop_for_a_second_stays_on_it(mutate, enabled, side):
    """The shoulder starts 0.1 rad from its stop and is pushed into it with 3 N·m beyond
    gravity for 1 s while the elbow swings free: it never passes the stop and ends exactly
    on it, at rest. A rigid drive holds it there from the impact on. Through backlash the
    link is held by the stiff tooth contact only: the motor's rebound frees it for a few ms
    after the first impact, and the elbow's swing later lifts it by the contact's
    compliance (micro-radians, a thousandth of a count)."""
    model = build_model(mutate)
    angle = 0.3 * side
    plant = ArmPlant(model, enabled, q0=[angle - 0.1 * side, 0.0], stops=[(0, angle, side)])
    log: list = []
    g0 = dynamics.gravity_torque(model, np.array([angle, 0.0]))[0]
    plant.advance([g0 + 3.0 * side, 0.0], STEPS_1S, log=log)
    q = np.array([e[0][0] for e in log])
    assert abs(plant.q[0] - angle) < 1e-6 and plant.qd[0] == 0.0
    assert np.all((q - angle) * side <= 0.0)  # not even one step beyond it
    reached = int(np.argmax(q == angle))
    assert 0 < reached < STEPS_1S // 10
    if mutate is None:
        assert np.all(q[reached:] == angle)
    else:
        assert np.abs(q[STEPS_1S // 10:] - angle).max() < 1e-5
    assert np.ptp(np.array([e[0][1] for e in log[reached:]])) > 0.1  # the elbow moved


@pytest.mark.parametrize("mutate, enabled", [RIGID, SPLIT])
def test_moving_away_from_a_hard_stop_is_free(mutate, enabled):
    """At rest on its upper stop, pulled down: the same motion as without the stop."""
    model = build_model(mutate)
    q0 = [0.3, 0.2]
    free, stopped = [], []
    ArmPlant(model, enabled, q0=q0).advance([-1.0, 0.5], 3000, log=free)
    ArmPlant(model, enabled, q0=q0, stops=[HardStop(0, 0.3, 1)]).advance(
        [-1.0, 0.5], 3000, log=stopped)
    assert free[-1][0][0] < 0.0
    assert np.array_equal(np.array([e[0] for e in free]), np.array([e[0] for e in stopped]))


def test_an_impact_on_a_stop_is_inelastic():
    """No gravity, no friction: the arm coasts into the shoulder's stop. The impact takes
    kinetic energy (none is made), and the elbow coasts on at constant energy after it."""
    model = build_model(set_key(["gravity"], 0.0))
    plant = ArmPlant(model, (), q0=[0.0, 0.0], qd0=[1.0, 0.5], stops=[(0, 0.05, 1)])

    def energy(p):
        m = dynamics.mass_matrix(model, p.q)
        return 0.5 * p.qd @ m @ p.qd

    e0 = energy(plant)
    plant.advance([0.0, 0.0], 400)  # 40 ms of the ~50 ms to the stop
    assert plant.q[0] < 0.05 and energy(plant) == pytest.approx(e0, rel=1e-6)
    plant.advance([0.0, 0.0], 200)
    assert plant.q[0] == 0.05 and plant.qd[0] == 0.0
    e1 = energy(plant)
    assert e1 < 0.5 * e0
    plant.advance([0.0, 0.0], 2000)
    assert plant.q[0] == 0.05 and energy(plant) == pytest.approx(e1, rel=1e-5)


def test_a_start_past_a_hard_stop_is_refused():
    with pytest.raises(ArmloopError, match="already past it"):
        ArmPlant(SEED, (), q0=[0.5, 0.0], stops=[(0, 0.3, 1)])
    with pytest.raises(ArmloopError, match="side must be"):
        ArmPlant(SEED, (), stops=[(0, 0.3, 0)])
    with pytest.raises(ArmloopError, match="joint must be"):
        ArmPlant(SEED, (), stops=[(2, 0.3, 1)])
    assert ArmPlant(SEED, (), q0=[0.3, 0.0], stops=[(0, 0.3, 1)]).q[0] == 0.3  # on it: fine
    assert math.isfinite(ArmPlant(SEED, (), stops=[(0, -0.3, -1)]).stops[0].angle)


# ----------------------------------------------------------------------------- the rig's inputs
# testfw.c -DTICK -DINPUT copies PINB, PINC and PIND into in_pins[] at the start of every
# tick, before its start marker: the rig's --watch there reports what that tick read. Its
# main loop keeps the pull-ups of ports B and C on and toggles PB5 every tick.

TIMEOUT = 120.0
POWER_UP = {"B0": 1, "C2": 0, "D4": 1}  # D4 has no pull-up: the rig alone holds it high


def _levels(mem: list[int]) -> dict[str, int]:
    pinb, pinc, pind = mem
    return {"B0": pinb & 1, "C2": pinc >> 2 & 1, "D4": pind >> 4 & 1}


def test_rig_options_and_commands_for_inputs():
    opts = RigOptions(inputs={"B0": 1, "C2": 0})
    assert opts.argv() == ["--input", "B0=1", "--input", "C2=0"]
    assert sensors_command([12, -3]) == "sensors 12 -3"
    assert sensors_command([12, -3], {"B0": 0, "C2": True}) == "sensors 12 -3 B0=0 C2=1"
    assert sensors_command([], {"B0": 1}) == "sensors B0=1"


@pytest.mark.simavr
def test_the_level_set_at_an_exchange_is_read_from_the_next_tick_on():
    """Tick 0 reads the power-up levels; the levels sent at exchange k (with ``sensors`` or
    with ``pins`` before it) are what tick k + 1 reads, whatever the firmware writes to its
    ports (pull-ups, an output toggled beside them); across a reset they hold."""
    fw = build_test_firmware(["TICK", "INPUT"], "input")
    addr = elf_symbols(fw.elf)[(None, "in_pins")][0]
    rng = np.random.default_rng(7)
    sent = [dict(POWER_UP)]
    with SimavrRig(fw.elf, lockstep=True, inputs=POWER_UP, watch=[f"{addr}:3"],
                   hang_periods=20) as rig:
        for k in range(16):
            ev = rig.wait_event("io", TIMEOUT)
            assert ev["n"] == k and _levels(ev["mem"]) == sent[k], k
            levels = {pin: int(rng.integers(2)) for pin in POWER_UP}
            sent.append(levels)
            if k == 15:
                rig.set_inputs(levels)
                rig.reset()  # released from the exchange by the reset
            elif k % 2:
                rig.set_inputs(levels)
                rig.send("sensors")
            else:
                rig.send(sensors_command([], levels))
        assert rig.wait_event("reset", TIMEOUT)["cause"] == "command"
        ev = rig.wait_event("io", TIMEOUT)  # the first tick after the reboot
        assert ev["n"] == 16 and _levels(ev["mem"]) == sent[16]
        assert any(s["B0"] != s["C2"] for s in sent) and len({str(s) for s in sent}) > 4
        rig.send("pins B1=1")  # not declared
        assert rig.wait_event("error", TIMEOUT)["command"] == "pins"
        rig.send("sensors B0=2")
        assert rig.wait_event("error", TIMEOUT)["command"] == "sensors"
        assert rig.quit().ok


@pytest.mark.parametrize("args", [
    ["--input", "D2", "--joint", "pwm=OC0B,dir=D7,enc=D2:D4"],  # an encoder input
    ["--input", "D7", "--joint", "pwm=OC0B,dir=D7,enc=D2:D4"],  # a direction output
    ["--input", "D5", "--joint", "pwm=OC0B,dir=D7,enc=D2:D4"],  # OC0B's pin
    ["--input", "B0", "--quad", "B:0:1:10:100:0"],
    ["--input", "B0", "--input", "B0=1"], ["--input", "E0"], ["--input", "B8"],
    ["--input", "B0=2"], ["--input", "B0="],
])
@pytest.mark.simavr
def test_the_rig_refuses_bad_inputs(args):
    fw = build_test_firmware(["TICK", "INPUT"], "input")
    proc = subprocess.run([str(build_rig()), "--elf", str(fw.elf), "--max-cycles", "1000", *args],
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=TIMEOUT)
    assert proc.returncode == 2, proc.stderr
    assert "rig:" in proc.stderr


# ----------------------------------------------------------------------------- limit switches

SHOULDER_LOW = LimitSwitch(0, -0.002, -1, 12, 0)  # pin 12 = PB4, to ground on a pull-up
ELBOW_HIGH = (1, 0.0005, 1, "A3", 1)  # pin A3 = PC3, active high


def test_switch_levels_and_pins_come_from_the_board_file():
    pp = PinPlant(SEED, q0=[-0.003, 0.0], switches=[SHOULDER_LOW, ELBOW_HIGH])
    assert [p.number for _, p in pp.switch_pins] == [12, 17]
    assert pp.power_up_levels == pp.input_levels() == {12: 0, 17: 0}
    assert pp.rig_levels({12: 0, 17: 1}) == {"B4": 0, "C3": 1}
    assert SHOULDER_LOW.level(-0.002) == 0 and SHOULDER_LOW.level(-0.0019) == 1  # q <= angle
    sw = LimitSwitch(*ELBOW_HIGH)
    assert sw.level(0.0005) == 1 and sw.level(0.0004) == 0  # q >= angle


@pytest.mark.parametrize("switch, message", [
    ((0, 0.1, 1, 2, 0), "already joint 'shoulder' pins.encoder_a"),
    ((0, 0.1, 1, 8, 0), "already joint 'elbow' pins.dir"),
    ((0, 0.1, 1, 0, 0), "UART RX"),
    ((0, 0.1, 1, 20, 0), "has no pin 20"),
    ((0, 0.1, 0, 12, 0), "side must be"),
    ((0, 0.1, 1, 12, 2), "active level"),
    ((2, 0.1, 1, 12, 0), "joint must be"),
])
def test_bad_switches_are_refused(switch, message):
    with pytest.raises(CosimError, match=message):
        PinPlant(SEED, switches=[switch])
    with pytest.raises(CosimError, match="already limit switch"):
        PinPlant(SEED, switches=[(0, 0.1, 1, 12, 0), (1, 0.1, 1, 12, 0)])


def test_a_switch_flips_at_the_tick_whose_start_angle_crosses_it():
    """Open-loop duty up, then down, across a switch at the upper end of the shoulder's
    travel: each tick's level is the one of the true angle at that tick's start in the
    plant's log, so it flips at the first tick starting at or past the trip angle."""
    sw = LimitSwitch(0, 0.02, 1, 12, 1)
    pp = PinPlant(SEED, switches=[sw])
    pp.power_up(27_000)
    levels, start_q = [], []
    for k in range(60):
        pp.tick([80 if k < 15 else 0, 20], 2)
        levels.append(pp.input_levels()[12])
        start_q.append(pp.log[pp.first_step + (k + 1) * pp.per_tick][0][0])
    assert start_q[-1] == pp.plant.q[0]
    assert levels == [int(q >= 0.02) for q in start_q]
    up, down = np.flatnonzero(np.diff(levels))  # up through the trip angle, and back down
    assert start_q[up] < 0.02 <= start_q[up + 1] and start_q[down] >= 0.02 > start_q[down + 1]


def test_the_prediction_records_the_levels_each_tick_reads():
    sw = [SHOULDER_LOW]
    pred = predict(SEED, 60, 27_000, 3_000, switches=sw, hard_stops=[(0, -0.0024, -1)])
    lv = pred.tick_inputs[12]
    assert lv[0] == 1  # the power-up level: the arm starts above the trip angle
    h = pred.t[1]
    for k in range(1, 60):  # the level of the true angle at each tick's start
        assert lv[k] == SHOULDER_LOW.level(pred.q[round(pred.tick_t[k] / h)][0])
    assert 0 in lv and pred.q[:, 0].min() == -0.0024  # sagged onto the stop, past the switch


@pytest.mark.simavr
def test_switch_levels_reach_the_firmware_and_match_the_prediction():
    """The seed arm's firmware holding its boot pose sags onto a hard stop below the
    shoulder's switch and is lifted off both again: the PINB/PINC bits at every tick start
    (the rig's --watch) are the levels the plant gave, and the prediction gives the same."""
    from armloop.codegen.firmware_build import build_firmware

    fw = build_firmware(SEED, "uno")
    sw, stops = [SHOULDER_LOW, ELBOW_HIGH], [(0, -0.004, -1)]
    PINB, PINC = 0x23, 0x26
    mem: list = []
    emu = cosimulate(SEED, fw.elf, 120, switches=sw, hard_stops=stops,
                     watch=[f"{PINB}:1", f"{PINC}:1"], on_tick=lambda k, ev: mem.append(ev["mem"]))
    pred = predict(SEED, len(emu.tick_duty), emu.first_tick_cycle, emu.tick_delay,
                   switches=sw, hard_stops=stops)
    assert np.array_equal(emu.tick_duty, pred.tick_duty)
    assert [m[0] >> 4 & 1 for m in mem] == emu.tick_inputs[12].tolist()
    assert [m[1] >> 3 & 1 for m in mem] == emu.tick_inputs[17].tolist()
    for pin in (12, 17):
        assert np.array_equal(emu.tick_inputs[pin], pred.tick_inputs[pin])
        assert len(np.flatnonzero(np.diff(emu.tick_inputs[pin]))) >= 2  # on and off again
    assert emu.q[:, 0].min() == -0.004
