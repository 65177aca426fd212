"""The TRACKING bound never faults a move the arm follows.

A perfect actuator (board_native's ideal plant) is one tick behind its setpoint: at
v_max its following error is ``v_max / rate``. The derived bound
(armloop.codegen.monitor.tracking_error) covers LAG_TICKS = 2 ticks of it, however small
``torque_limit / (2 kp)`` is: before, a fast joint with a fine encoder at 1 kHz (16 bits,
generated seed 1059) had a bound of 22 counts against 43 counts per tick at v_max, and
the board latched TRACKING on a move the model tracks within 3 counts.
"""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from armloop.codegen.arm_generator import generated_arm_dict
from armloop.codegen.monitor import LAG_TICKS, monitor
from armloop.codegen.quantize import quantize
from armloop.host.model.arm import model_from_dict
from tests.support import generated_arm


def _covers_the_lag(model) -> None:
    rate = model.control.rate_hz
    for j, mon in zip(model.joints, monitor(model, quantize(model)), strict=True):
        if j.safety.tracking_error is not None:
            continue  # the TOML's own bound
        cpr = j.encoder.counts / (2 * math.pi)
        one_tick_q8 = j.limits.v_max / rate * cpr * 256
        assert mon.error_q8 >= min((1 << 31) - 1, LAG_TICKS * one_tick_q8 - 1), (
            j.name, mon.error_q8, one_tick_q8)


@settings(derandomize=True, max_examples=80, deadline=None)
@given(seed=st.integers(0, 100_000))
def test_the_bound_covers_two_ticks_at_v_max_on_generated_arms(seed):
    _covers_the_lag(generated_arm(seed))


def test_the_fast_fine_joint_at_1_khz():
    """The hard case: the arm the board faulted, a 16-bit joint at 1 kHz whose
    ``torque_limit / (2 kp)`` is half a tick of motion at v_max."""
    model = model_from_dict(generated_arm_dict(1059)[0], "generated-1059")
    j = model.joints[0]
    cpr = j.encoder.counts / (2 * math.pi)
    assert j.drive.torque_limit / (2 * j.gains.kp) < j.limits.v_max / model.control.rate_hz
    assert cpr > 10_000 and model.control.rate_hz >= 1000
    _covers_the_lag(model)
