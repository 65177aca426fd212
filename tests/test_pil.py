"""PIL: the product firmware's control step through PIL_STEP frames, against the integer
reference, on every target that runs the firmware.

The same test functions run on the native board program (a pty), the real ELF on the
emulated Uno (simavr) and a real board (``ARMLOOP_TEST_PORT``; skipped without it). The
expected outputs come from ``armloop.codegen.intref``: the vectorised batch reference for the
bulk vectors, the scalar ``control_step`` for the hand-built cases.
"""

from __future__ import annotations

import copy
import json
import os
import tomllib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen import intref
from armloop.codegen.quantize import quantize
from armloop.hil.targets import pil as P
from armloop.host.model.arm import load_model, model_from_dict
from tests.support import SEED_ARM as SEED_PATH
from tests.support import SIX_ARM

SEED = load_model(SEED_PATH)
F = quantize(SEED)
TEST_PORT = os.environ.get("ARMLOOP_TEST_PORT", "")
#: Control-step vectors per target in the bulk test (the emulated Uno is the slow one).
VECTORS = {"native-board": 8_000, "simavr": 4_000, "serial": 4_000}

TARGETS = [
    pytest.param("native-board", marks=pytest.mark.native),
    pytest.param("simavr", marks=pytest.mark.simavr),
    # a board running the seed arm's firmware
    pytest.param("serial", marks=pytest.mark.board),
]


def three_joint_arm():
    """The seed arm with a third (wrist) joint; the Uno wiring is assigned by codegen."""
    data = tomllib.loads(SEED_PATH.read_text())
    wrist = copy.deepcopy(data["joint"][1])
    wrist["name"] = "wrist"
    wrist["link"]["length"] = 0.08
    wrist.pop("pins", None)
    data["joint"].append(wrist)
    return model_from_dict(data, "three_joint.toml")


@pytest.fixture(scope="module", params=TARGETS)
def board(request):
    with P.pil_target(SEED, request.param, TEST_PORT or None) as target:
        yield target


def word(mode: int, ff: int, reset: bool = False) -> int:
    return mode | ff << 8 | (P.PIL_RESET if reset else 0)


def scalar_reference(rows: list[list[int]], n: int, f=F) -> np.ndarray:
    """Outputs of the scalar integer reference for PIL rows (reset flag honoured)."""
    s = None
    out = []
    for r in rows:
        q_meas, q_des = r[:n], r[n:2 * n]
        qd, qdd, w = r[2 * n:3 * n], r[3 * n:4 * n], r[4 * n]
        if w & P.PIL_RESET or s is None:
            assert w & P.PIL_RESET, "a sequence must start with a reset"
            s = intref.control_reset(f, q_meas)
        o = intref.control_step(f, s, q_meas, q_des, qd, qdd, w & 0xFF, (w >> 8) & 0xFF)
        out.append(o.duty + o.torque + o.ff)
    return np.array(out, dtype=np.int64)


# ----------------------------------------------------------------------------- every target


def test_thousands_of_vectors_match_the_integer_reference(board):
    r = P.check_pil(board, SEED, VECTORS[board.name], seed=3)
    assert r["mismatches"] == 0, r
    step = r["functions"]["armloop_control_step"]
    assert step["vectors"] >= VECTORS[board.name]
    assert r["functions"]["armloop_gravity"]["vectors"] >= VECTORS[board.name] // 8
    kinds = r["kinds"]
    assert set(kinds) == {"trajectory", "windup", "edge", "random"}
    assert all(k["vectors"] > 0 and k["mismatches"] == 0 for k in kinds.values())
    # and the target's gravity torques sit within the formats' budget of the float model
    fb = r["float_budget"]
    assert fb["poses"] > 0 and fb["within"], fb
    assert kinds["trajectory"]["vectors"] > 1000  # two planned moves of the seed arm
    s = r["stats"]
    assert s["reruns"] == 0 and s["vectors_per_s"] > 0
    if board.name != "native-board":  # an AVR measures its step with Timer1
        assert 0 < s["cycles_max"] < 16_000_000 // int(SEED.control.rate_hz)


def test_known_cases(board):
    n = 2
    q = [300, -200]
    g = intref.gravity(F, [v * 256 for v in q])
    rows = [
        # LIMP: no output, state reset
        q + [5000, -5000] + [100, 100] + [10, 10] + [word(intref.MODE_LIMP, 3, True)],
        # HOLD on the measured pose, gravity only, right after a reset: torque = g exactly
        q + [v * 256 for v in q] + [0, 0] + [0, 0] + [word(intref.MODE_HOLD, 1, True)],
        # TRACK with full feed-forward, then a sign change of the error
        q + [v * 256 + 900 for v in q] + [40, -40] + [3, -3] + [word(intref.MODE_TRACK, 3)],
        q + [v * 256 - 900 for v in q] + [40, -40] + [3, -3] + [word(intref.MODE_TRACK, 3)],
    ]
    got, cycles = board.run(np.array(rows))
    assert got[0].tolist() == [0] * (3 * n)
    lim = [j.torque_limit for j in F.joints]
    assert got[1, n:2 * n].tolist() == [max(-m, min(m, v)) for v, m in zip(g, lim, strict=True)]
    assert got[1, 2 * n:].tolist() == g
    np.testing.assert_array_equal(got, scalar_reference(rows, n))
    assert cycles.shape == (4,)


def test_the_state_carries_across_steps_until_a_reset(board):
    rng = np.random.default_rng(11)
    e_max = [j.e_max for j in F.joints]
    wind = [[100, -50] + [100 * 256 + e_max[0], -50 * 256 - e_max[1]] + [0, 0, 0, 0]
            + [word(intref.MODE_TRACK, 3, k == 0)] for k in range(24)]
    after = [[int(v) for v in rng.integers(-400, 400, 2)] for _ in range(6)]
    tail = [qm + [v * 256 + 500 for v in qm] + [10, 10, 1, 1] + [word(intref.MODE_TRACK, 3)]
            for qm in after]
    carried = wind + tail
    fresh = wind + [tail[0][:-1] + [tail[0][-1] | P.PIL_RESET]] + tail[1:]
    want_carried, want_fresh = scalar_reference(carried, 2), scalar_reference(fresh, 2)
    assert (want_carried[24:] != want_fresh[24:]).any()  # the wound-up integral shows
    got_carried, _ = board.run(np.array(carried))
    got_fresh, _ = board.run(np.array(fresh))
    np.testing.assert_array_equal(got_carried, want_carried)
    np.testing.assert_array_equal(got_fresh, want_fresh)


def test_gravity_through_the_step_at_limits_and_half_turns(board):
    cpr = np.array([j.counts_per_rad for j in F.joints])
    half = np.array([1 << (j.bits + 7) for j in F.joints])
    q = np.array([np.round(SEED.q_min * cpr * 256), np.round(SEED.q_max * cpr * 256),
                  [0, 0], half, -half, half - 1, [1, -1]], dtype=np.int64)
    np.testing.assert_array_equal(board.gravity(q), intref.gravity_batch(F, q))


# ----------------------------------------------------------------------------- native board


@pytest.fixture(scope="module")
def native_board():
    with P.pil_target(SEED, "native-board") as target:
        yield target


step_row = st.tuples(
    st.lists(st.integers(-2**23, 2**23), min_size=2, max_size=2),
    st.lists(st.integers(-2**31, 2**31 - 1), min_size=2, max_size=2),
    st.lists(st.integers(-2**20, 2**20), min_size=4, max_size=4),
    st.sampled_from([intref.MODE_LIMP, intref.MODE_HOLD, intref.MODE_TRACK]),
    st.integers(0, 3))


@pytest.mark.native
@settings(derandomize=True, max_examples=60, deadline=None)
@given(st.lists(step_row, min_size=1, max_size=8))
def test_any_sequence_matches_the_scalar_reference(native_board, seq):
    rows = [qm + qdes + dd + [word(mode, ff, k == 0)]
            for k, (qm, qdes, dd, mode, ff) in enumerate(seq)]
    got, _ = native_board.run(np.array(rows))
    np.testing.assert_array_equal(got, scalar_reference(rows, 2))


@pytest.mark.native
def test_results_survive_a_lossy_line():
    from armloop.hil.targets.native_board import NativeBoard
    from armloop.host.link.faults import FaultProxy, Faults
    from armloop.host.link.session import BoardLink

    faults = Faults(drop=0.002, corrupt=0.002)
    with NativeBoard(SEED) as b, FaultProxy(b.port, to_board=faults, to_host=faults,
                                            seed=5) as proxy:
        link = BoardLink.open(proxy.port, SEED, "seed_arm.toml", handshake_timeout=10.0)
        with P.PilControl(link, SEED, "native-board").start() as target:
            r = P.check_pil(target, SEED, 1000, seed=9, trajectory_moves=0)
    assert r["mismatches"] == 0
    hit = proxy.counts
    assert hit["to_board"].dropped + hit["to_host"].dropped > 0
    assert r["stats"]["link"]["retransmissions"] > 0


@pytest.mark.native
@pytest.mark.simavr
def test_three_joint_arm_on_the_native_board_and_the_emulated_uno():
    model = three_joint_arm()
    for name in ("native-board", "simavr"):
        with P.pil_target(model, name) as target:
            # the closed-loop move once, natively; the emulated Uno gets the other kinds
            native = name == "native-board"
            r = P.check_pil(target, model, 1500 if native else 500,
                            trajectory_moves=1 if native else 0)
        assert r["mismatches"] == 0, (name, r)
        assert r["functions"]["armloop_control_step"]["vectors"] >= (1500 if native else 500)


# ----------------------------------------------------------------------------- vectors, limits


def test_windup_vectors_reach_the_integral_clamp_and_the_anti_windup_stop():
    vec = P.windup_vectors(SEED, 8, seed=2)
    rows = P.frame_inputs(vec, 2).tolist()
    i_lim = np.array([j.i_limit for j in F.joints])
    lim = np.array([j.torque_limit for j in F.joints])
    clamped = frozen = 0
    for k, r in enumerate(rows):
        if k % vec.steps == 0:
            s = intref.control_reset(F, r[:2])
        before = np.array(s.integral)
        o = intref.control_step(F, s, r[:2], r[2:4], r[4:6], r[6:8], r[8] & 0xFF,
                                r[8] >> 8 & 0xFF)
        after = np.array(s.integral)
        clamped += int((np.abs(after) == i_lim).any())
        # anti-windup: torque saturated in the error's direction, integral held
        e = np.array(r[2:4]) - np.array(r[:2]) * 256
        frozen += int(((np.abs(o.torque) == lim) & (after == before) & (e != 0)).any())
    assert clamped > 0 and frozen > 0


def test_vectors_start_every_sequence_with_a_reset():
    pv = P.pil_vectors(SEED, 2000, trajectory_moves=1)
    for _, v in pv.groups:
        w = P.frame_inputs(v, 2)[:, -1]
        assert (w[::v.steps] & P.PIL_RESET).all()
        assert not (np.delete(w, np.arange(0, len(w), v.steps)) & P.PIL_RESET).any()
        first = v.q_meas.reshape(-1, v.steps, 2)[:, 0, :]
        np.testing.assert_array_equal(v.state0, P.reset_state(first, 2))
    assert 2000 <= pv.calls <= 2000 + P.SEQUENCE_STEPS * 4


@pytest.mark.parametrize(("n", "supported", "window"), [(1, True, 3), (2, True, 2),
                                                       (3, True, 2), (4, False, 1)])
def test_pil_limit_and_uart_window(n, supported, window):
    assert P.pil_supported(n) is supported
    assert P.uart_window(n) == window


def test_six_joint_arm_is_refused_with_the_reason():
    six = load_model(SIX_ARM)
    with pytest.raises(P.PilError, match="at most 3 joints"):
        P.pil_vectors(six, 100)


@pytest.mark.native
def test_a_state_pil_cannot_set_is_refused(native_board):
    vec = P.windup_vectors(SEED, 1)
    state0 = vec.state0.copy()
    state0[0, 0] = 5  # an integral: PIL can only reset
    with pytest.raises(P.PilError, match="reset state"):
        native_board.control(state0, vec.q_meas, vec.q_des, vec.qd_des, vec.qdd_des,
                             vec.mode, vec.ff, vec.steps)
    rows = P.frame_inputs(vec, 2)
    rows[0, -1] &= ~P.PIL_RESET
    with pytest.raises(P.PilError, match="must reset"):
        native_board.run(rows)


# ----------------------------------------------------------------------------- CLI


@pytest.mark.native
def test_cli_native_board_json(capsys):
    from armloop.host.app.cli import main

    rc = main(["hil", str(SEED_PATH), "--target", "native-board", "--vectors", "1500",
               "--seed", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert out["mismatches"] == 0
    assert out["functions"]["armloop_control_step"]["vectors"] >= 1500
    assert out["functions"]["armloop_gravity"]["mismatches"] == 0
    assert out["pil"]["stats"]["vectors_per_s"] > 0


def test_cli_serial_without_a_port_is_skipped_and_says_so(capsys):
    from armloop.host.app.cli import main

    assert main(["hil", str(SEED_PATH), "--target", "serial"]) == 0
    assert "skipped: no port given" in capsys.readouterr().out


def test_cli_serial_pil_needs_the_limp_confirmation(capsys):
    from armloop.host.app.cli import main

    rc = main(["hil", str(SEED_PATH), "--target", "serial", "--port", "/dev/null"])
    assert rc == 2
    assert "--limp-ok" in capsys.readouterr().err


def test_cli_six_joints_over_pil_is_skipped_with_the_reason(capsys):
    """An arm the PIL frames cannot carry is not an error of the arm: the target says it is
    skipped and why, as the serial target without a port does."""
    from armloop.host.app.cli import main

    rc = main(["hil", str(SIX_ARM), "--target",
               "native-board"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "native-board: skipped:" in out and "at most 3 joints" in out
