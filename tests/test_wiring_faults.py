"""Wiring faults on the emulated board: a blocked joint, an unplugged encoder and swapped
motor leads, each on the seed arm and on generated arms, the firmware on simavr against
its Python prediction, judged by the drive watch's rules (docs/safety.md, "Wiring faults
on the emulated board").

The unit part checks the faulty arm at the pins (:class:`armloop.hil.wiring.Wiring` in
:class:`armloop.hil.cosim.PinPlant`), the bounds, and RUNAWAY's rule in the integer
reference; the emulated part runs the scenarios (``wiring-*`` in
:data:`armloop.hil.scenarios.SCENARIOS`, adapted to each arm).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from armloop.codegen.monitor import RUNAWAY_TICKS, monitor
from armloop.codegen.quantize import quantize
from armloop.codegen.runtime_ref import FAULT, RUNAWAY, STOPPING, STUCK, TRACKING, Runtime
from armloop.hil.cosim import PinPlant, duty_torque
from armloop.hil.prediction import predict
from armloop.hil.scenarios import SCENARIOS, fault_start, for_arm, run_scenario
from armloop.hil.simavr_rig import F_CPU
from armloop.hil.wiring import Wiring, runaway_bound, tracking_stop_bound
from armloop.host.model.arm import load_model
from armloop.host.model.errors import ArmloopError
from tests.support import SEED_ARM, generated_arm, on_uno_pins

SEED = load_model(SEED_ARM)
#: a 9-bit potentiometer joint at 200 Hz: its stop ends before the stuck time runs out
GEN = on_uno_pins(generated_arm(5, 1))
#: a 10-bit potentiometer joint at 1 kHz: a runaway slower than a count a tick at first
GEN_FAST = on_uno_pins(generated_arm(29, 1))
ARMS = {"seed": SEED, "gen1": GEN, "gen23": GEN_FAST}


# ----------------------------------------------------------------------------- unit


def test_wiring_is_checked():
    with pytest.raises(ArmloopError, match="dead_at must be a time >= 0 s"):
        Wiring(dead_encoder=(0,), dead_at=-1.0)
    with pytest.raises(ArmloopError, match="reversed_motor joint 2 out of range 0..1"):
        PinPlant(SEED, wiring=Wiring(reversed_motor=(2,)))
    assert not Wiring().faulty and Wiring(dead_encoder=[1]).dead_encoder == (1,)


def test_a_reversed_motor_delivers_the_negated_torque():
    sound, rev = PinPlant(SEED), PinPlant(SEED, wiring=Wiring(reversed_motor=(1,)))
    for pp in (sound, rev):
        pp.power_up(80_000)
    a, _ = sound.tick([100, 60], 2)
    b, _ = rev.tick([100, 60], 2)
    assert a.tolist() == pytest.approx(duty_torque(sound.formats, [100, 60]).tolist())
    assert b.tolist() == pytest.approx([a[0], -a[1]])


def test_a_dead_encoder_keeps_the_reading_it_had_when_it_died():
    pp = PinPlant(SEED, wiring=Wiring(dead_encoder=(0,), dead_at=0.02))
    pp.power_up(80_000)
    seen = [pp.tick([-120, 0], 2)[1] for _ in range(12)]  # the shoulder falls, driven down
    k_dead = next(k for k in range(12) if pp.tick_start(k + 1) >= 0.02)
    at_death = math.floor(float(pp.log[round(0.02 / pp.h)][0][0]) * 4096 / (2 * math.pi) + 0.5)
    assert seen[k_dead - 1][0] != at_death  # it was moving before
    assert all(s[0] == at_death for s in seen[k_dead:])
    assert len({s[1] for s in seen}) > 1  # the elbow's encoder still counts
    assert pp.plant.q[0] < (at_death - 3) * 2 * math.pi / 4096  # the shoulder went on


def test_runaway_bound_of_the_seed_arm():
    """E = 10° (the derived 11.5° clamped), one count 0.088°, A from the dynamics."""
    b = runaway_bound(SEED, 0)
    assert math.degrees(b.error) == pytest.approx(10.0)
    assert b.count == pytest.approx(2 * math.pi / 4096)
    r = RUNAWAY_TICKS
    d0 = b.error + (r + 1.5) * b.count
    assert b.speed ** 2 == pytest.approx(2 * b.accel * (d0 + r * b.speed * b.dt))
    assert b.excursion == pytest.approx(d0 + (r + 2) * b.speed * b.dt + 2 * b.accel * b.dt ** 2)
    assert 20 < math.degrees(b.excursion) < 60


def test_tracking_stop_bound():
    # 10° behind a setpoint at 1 rad/s with 0.5° already: 0.166 s, then 20 ticks + 1
    assert tracking_stop_bound(math.radians(10), math.radians(0.5), 1.0, 20, 0.005) == (
        pytest.approx(math.radians(9.5) + 0.105))


def _held_runtime(model, counts_per_tick, ticks):
    """A runtime holding 0 while its count runs off downwards at ``counts_per_tick``."""
    rt = Runtime(model)
    for k in range(ticks):
        rt.tick([-math.floor(k * counts_per_tick + 0.5)] + [0] * (model.n - 1))
        if rt.state == FAULT:
            return rt, k
    return rt, None


def test_a_runaway_slower_than_a_count_a_tick_is_caught():
    """Ticks without a count change neither count nor end the run: at a third of a count a
    tick RUNAWAY latches on the third tick whose count moved, not never (TRACKING)."""
    mon = monitor(SEED, quantize(SEED))[0]
    e_counts = mon.error_q8 / 256
    rt, k = _held_runtime(SEED, 1 / 3, 600)
    assert rt.fault == RUNAWAY and rt.fault_joint == 0
    # the count changes every third tick; the first beyond E is one of them
    first_beyond = next(i for i in range(600) if math.floor(i / 3 + 0.5) > e_counts)
    assert k == first_beyond + 3 * (RUNAWAY_TICKS - 1)
    rt_fast, k_fast = _held_runtime(SEED, 4.0, 100)
    assert rt_fast.fault == RUNAWAY and k_fast == math.floor(e_counts / 4) + RUNAWAY_TICKS


def test_knocks_the_drive_pushes_back_are_not_a_runaway():
    """Beyond the bound, moved against the torque twice (still ticks between), then back
    with it, and again: no RUNAWAY (a tick moving with the torque ends the run)."""
    rt = Runtime(SEED)
    rt.tick([0, 0])
    e = monitor(SEED, quantize(SEED))[0].error_q8 // 256
    for q in [-(e + 5), -(e + 5), -(e + 9), -(e + 9), -(e + 6), -(e + 6), -(e + 10), -(e + 4)]:
        rt.tick([q, 0])
    assert rt.fault != RUNAWAY


def test_the_runaway_bound_holds_on_generated_arms():
    """The integer reference against the plant (no board): a reversed motor on each joint of
    generated arms at the boot hold; RUNAWAY (or, on a coupled arm, first another joint's
    fault) cuts it before it goes further than :func:`runaway_bound`."""
    checked = 0
    for seed, joints in [(s, 1) for s in range(0, 40, 3)] + [(s, 2) for s in (0, 3, 5, 19)]:
        m = generated_arm(seed, joints)
        rate = m.control.rate_hz
        for j in range(m.n):
            p = predict(m, int(0.3 * rate), 80_000, 3_000, wiring=Wiring(reversed_motor=(j,)))
            d = p.tick_duty[:, j]
            if not np.any(d == 0) or np.any(d[-1:] != 0):
                continue  # an arm its torque cannot hold at the zero pose
            k_cut = int(np.nonzero(d)[0].max()) + 1  # the first tick of no drive at all
            assert p.status["fault"] != 0
            t_cut = p.tick_t[k_cut] + 3_000 / F_CPU
            excursion = np.abs(p.q[p.t <= t_cut, j] - p.q[0, j]).max()
            assert excursion <= runaway_bound(m, j).excursion, (seed, joints, j)
            checked += 1
    assert checked >= 15


# ----------------------------------------------------------------------------- emulated


def _case(arm: str, fault: str):
    """The scenario as it runs on ``arm``: the seed's own, a generated arm's derived from it
    (:func:`armloop.hil.scenarios.for_arm`: the move, the fault half-way into it, the
    expected fault and the run's length from the arm's dynamics and drive watch)."""
    return ARMS[arm], for_arm(ARMS[arm], SCENARIOS[f"wiring-{fault}"])


CASES = [("seed", "blocked"), ("seed", "dead-encoder"), ("seed", "reversed"),
         ("gen1", "blocked"), ("gen1", "dead-encoder"), ("gen1", "reversed"),
         ("gen23", "reversed")]
_RESULTS: dict = {}


def result(arm: str, fault: str):
    if (arm, fault) not in _RESULTS:
        model, sc = _case(arm, fault)
        _RESULTS[arm, fault] = run_scenario(model, sc)
    return _RESULTS[arm, fault]


@pytest.mark.simavr
@pytest.mark.parametrize("arm,fault", CASES)
def test_the_fault_latches_with_its_joint_as_predicted(arm, fault):
    r = result(arm, fault)
    e, p, f = r.emulated, r.predicted, r.figures
    assert r.passed, {k: v for k, v in r.checks.items() if not v}
    assert e.status["fault"] == r.scenario.expect_fault and e.status["fault_joint"] == 0
    assert e.status["state"] == "FAULT"
    # the emulated board is its prediction: every count, duty, state and setpoint
    assert f["max_count_diff"] == 0 and f["max_duty_diff"] == 0
    assert f["state_mismatches"] == 0 and f["max_setpoint_diff_q8"] == 0
    assert f["fault_tick"] == f["fault_tick_predicted"] == p.tick_state.index(FAULT)
    assert e.status["q_meas"] == e.tick_counts[-1].tolist()


def _watch(r):
    model = r.model
    mon = monitor(model, quantize(model))[0]
    e = r.emulated
    n = min(len(e.tick_state), len(e.tick_counts))
    c = e.tick_counts[:n, 0].astype(np.int64)
    err = e.tick_setpoint_q8[:n, 0].astype(np.int64) - c * 256
    return mon, e, c, err, np.abs(err) > mon.error_q8


@pytest.mark.simavr
@pytest.mark.parametrize("arm,fault", [c for c in CASES if c[1] != "reversed"])
def test_a_joint_that_stops_following_is_stopped_in_the_time_derived(arm, fault):
    """TRACKING's stop on the track_ticks-th tick beyond E, within the bound from where the
    joint stopped following; then STUCK latches in the stop (the seed: the stop, v/a_max =
    0.5 s, outlasts the stuck time) or the stop ends first and TRACKING latches."""
    r = result(arm, fault)
    if arm == "gen1":  # the case the arm is here for: its stop ends before the stuck time
        assert r.scenario.expect_fault == TRACKING
    mon, e, c, err, beyond = _watch(r)
    dt = r.model.control.dt
    k_t = e.tick_state.index(STOPPING)
    assert e.tick_state[k_t - 1] == "RUN"
    k_e = int(np.argmax(beyond))
    assert beyond[k_e:k_t + 1].all() and k_t == k_e + mon.track_ticks - 1
    t0 = fault_start(r.scenario)
    k0 = int(np.searchsorted(e.tick_t, t0))
    frozen = c[k0 + 1]
    assert np.all(c[k0 + 1:] == frozen)  # blocked or blind: the count does not change
    sp = e.tick_setpoint_q8[:, 0] / 256.0
    speed = np.abs(np.diff(sp[k0 - 1:k_t + 1])).min() / dt  # counts/s
    bound = tracking_stop_bound(mon.error_q8 / 256, err[k0 - 1] / 256, speed, mon.track_ticks,
                                dt)
    assert 0 < e.tick_t[k_t] - t0 <= bound
    torque = r.predicted.tick_torque[:, 0]
    at_limit = np.abs(torque) >= mon.torque_limit
    k_f = e.tick_state.index(FAULT)
    if e.status["fault"] == STUCK:
        assert e.tick_state[k_f - 1] == STOPPING  # latched in the stop
        assert at_limit[k_f - mon.stuck_ticks + 1:k_f + 1].all()
        assert not at_limit[k_f - mon.stuck_ticks]
        assert np.all(e.tick_duty[k_f + 1:, 0] == 0)  # limp: the drive is cut
    else:
        assert e.status["fault"] == TRACKING and e.tick_state[k_f - 1] == STOPPING
        k1 = k_f  # where the torque's run at its limit began (the count is frozen)
        while k1 > 0 and at_limit[k1 - 1]:
            k1 -= 1
        k_s = k1 + mon.stuck_ticks - 1  # STUCK's time runs out here
        assert k_s > k_f  # not before the stop ended
        # still at its limit against the block: STUCK cuts the limp drive later, the first
        # fault (TRACKING) kept
        assert k_s + 1 < len(e.tick_duty) and at_limit[k_f:k_s + 1].all()
        assert np.all(e.tick_duty[k_s + 1:, 0] == 0) and np.all(e.tick_duty[k1:k_s + 1, 0])


@pytest.mark.simavr
def test_a_blocked_joint_does_not_move_and_a_blind_one_does():
    """The board sees the same frozen count; the blocked shoulder stays put, the unplugged
    one is driven on unseen until STUCK cuts it, and coasts."""
    blocked, dead = result("seed", "blocked"), result("seed", "dead-encoder")
    for r in (blocked, dead):
        t0 = fault_start(r.scenario)
        i0 = int(np.searchsorted(r.emulated.t, t0 + r.model.control.dt))
        travel = np.degrees(np.abs(r.emulated.q[i0:, 0] - r.emulated.q[i0, 0]).max())
        if r is blocked:
            assert travel < 1e-9
        else:
            assert travel > 90.0 and r.figures["blind_travel_deg"] > 90.0


@pytest.mark.simavr
@pytest.mark.parametrize("arm", ["seed", "gen1", "gen23"])
def test_a_reversed_motor_is_cut_before_it_moves_the_joint_beyond_the_bound(arm):
    """RUNAWAY on the RUNAWAY_TICKS-th tick whose count moved against the torque, from the
    first beyond E (exactly RUNAWAY_TICKS − 1 ticks later while the joint moves a count a
    tick or faster); the joint's true angle never further from its power-up pose than the
    bound until the cut takes effect, and no drive on it after."""
    r = result(arm, "reversed")
    mon, e, c, err, beyond = _watch(r)
    k_e = int(np.argmax(beyond))
    k_f = e.tick_state.index(FAULT)
    assert e.status["fault"] == RUNAWAY
    moved_against = [k for k in range(k_e, k_f + 1) if (c[k] - c[k - 1]) * np.sign(err[k]) < 0]
    assert len(moved_against) == RUNAWAY_TICKS and moved_against[-1] == k_f
    assert all(c[k] == c[k - 1] or k in moved_against for k in range(k_e, k_f + 1))
    if arm == "seed":
        assert k_f == k_e + RUNAWAY_TICKS - 1
    if arm == "gen23":  # the case the arm is here for: slower than a count a tick at first
        assert k_f > k_e + RUNAWAY_TICKS - 1
    # the cut takes effect with the next tick's duty, written delay cycles into it
    t_cut = e.tick_t[k_f + 1] + e.tick_delay[k_f + 1] / F_CPU
    upto = e.t <= t_cut
    excursion = np.abs(e.q[upto, 0] - e.q[0, 0]).max()
    bound = runaway_bound(r.model, 0)
    assert excursion <= bound.excursion
    assert excursion > bound.error  # it did run away past E before the watch could tell
    assert np.all(e.tick_duty[k_f + 1:, 0] == 0)
    assert np.all(e.tick_applied[k_f + 1:, 0] == 0.0)


@pytest.mark.simavr
def test_an_encoder_unplugged_in_the_hold_shows_only_once_a_streamed_move_starts():
    """The product firmware, streamed: a reading that stops changing while the arm holds is
    what a healthy hold shows (the torque that held it holds it on); the move then leaves
    the frozen reading and the watch stops it as mid-move. The session's prediction sees
    the same faulty arm."""
    r = run_scenario(SEED, "stream-wiring-dead-encoder")
    e, f = r.emulated, r.figures
    assert r.passed, {k: v for k, v in r.checks.items() if not v}
    assert f["max_count_diff"] == 0 and f["max_duty_diff"] == 0 and f["state_mismatches"] == 0
    assert e.status["fault"] == STUCK and r.session.moves[0].error_type == "BoardFaultError"
    k_dead = int(np.searchsorted(e.tick_t, r.scenario.wiring.dead_at))
    # quiet from the tick that found the encoder dead until the setpoint left the hold
    assert r.move_start_tick > k_dead and f["silent_ticks"] >= r.move_start_tick - k_dead
    i0, i1 = (int(np.searchsorted(e.t, e.tick_t[k])) for k in (k_dead, r.move_start_tick))
    held = np.degrees(np.abs(e.q[i0:i1, 0] - e.q[i0, 0]).max())
    assert held < 0.2  # blind, the shoulder still held
    assert f["blind_travel_deg"] > 90.0  # and then driven on unseen
