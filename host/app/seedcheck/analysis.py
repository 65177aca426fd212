"""The seed's figures on control period and delay ("How Control Period and Latency Eat
Away at Stability"), recomputed by :mod:`armloop.host.model.analysis`.

The seed takes a crossover of 20 rad/s and the 1.5-period rule. Besides the rule's own
arithmetic, the ``delay.zoh_phase_lag`` figures measure the same lag from the exact
zero-order-hold discretisation of a pure inertia with a one-period computation delay,
which the rule approximates (and, for J s², equals).
"""

from __future__ import annotations

import math

from armloop.host.app.seedcheck import figure
from armloop.host.model.analysis import (
    LinearPlant,
    delay_phase_lag,
    effective_delay,
    sampling_phase_lag,
)

SEED_CROSSOVER = 20.0  # rad/s
SEED_INERTIA = 0.02  # kg·m²
_TABLE = {1000: (1.50, 1.72), 200: (7.50, 8.59), 100: (15.00, 17.19), 50: (30.00, 34.38)}


def _lag_deg(rate: float) -> float:
    return math.degrees(delay_phase_lag(SEED_CROSSOVER, effective_delay(rate)))


def _zoh_lag_deg(rate: float) -> float:
    plant = LinearPlant(SEED_INERTIA, 0.0)
    return math.degrees(sampling_phase_lag(plant, SEED_CROSSOVER, 1.0 / rate, 1.0))


def _register(rate: int, delay_ms: float, lag_deg: float) -> None:
    figure(f"delay.effective_delay_ms@{rate}Hz", seed=delay_ms, digits=2,
           description=f"1.5 control periods at {rate} Hz, ms")(
        lambda: effective_delay(rate) * 1e3)
    figure(f"delay.phase_lag@{rate}Hz", seed=lag_deg, digits=2,
           description=f"phase lag of 1.5 periods at 20 rad/s, {rate} Hz, deg")(
        lambda: _lag_deg(rate))
    figure(f"delay.zoh_phase_lag@{rate}Hz", seed=lag_deg, digits=2,
           description=f"the same lag from the exact ZOH + one-period-delay plant, {rate} Hz, "
           "deg")(lambda: _zoh_lag_deg(rate))


for _rate, (_ms, _deg) in _TABLE.items():
    _register(_rate, _ms, _deg)


@figure("delay.crossover_hz", seed=3.2, digits=1,
        description="the assumed 20 rad/s crossover in Hz ('about 3.2Hz')")
def crossover_hz() -> float:
    return SEED_CROSSOVER / (2.0 * math.pi)


@figure("delay.phase_lag_rad@50Hz", seed=0.600, digits=3,
        description="20 rad/s × 0.030 s, rad")
def lag_rad_50() -> float:
    return delay_phase_lag(SEED_CROSSOVER, effective_delay(50.0))


@figure("delay.phase_lag_rad@1000Hz", seed=0.030, digits=3,
        description="20 rad/s × 0.0015 s, rad")
def lag_rad_1000() -> float:
    return delay_phase_lag(SEED_CROSSOVER, effective_delay(1000.0))


@figure("delay.phase_lag_difference", seed=32.66, digits=2,
        description="phase margin lost going from 1000 Hz to 50 Hz, deg")
def lag_difference() -> float:
    return _lag_deg(50.0) - _lag_deg(1000.0)


@figure("delay.phase_lag_difference_rounded", seed=32.7, digits=1,
        description="the same, as the prose rounds it ('32.7 degrees ... vanishes'), deg")
def lag_difference_rounded() -> float:
    return _lag_deg(50.0) - _lag_deg(1000.0)
