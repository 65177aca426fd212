"""Seed figures of the PID section, the encoder-noise aside and the gravity table."""

from __future__ import annotations

import math
from functools import cache

import numpy as np

from armloop.host.app.seedcheck import figure
from armloop.host.model.arm import ArmModel, load_model
from armloop.host.model.control import (
    SEED_TAU_GRAVITY,
    StepSummary,
    seed_joint_simulation,
    summarize_step,
)
from armloop.host.model.dynamics import gravity_torque
from armloop.host.model.resources import example

SEED_ARM = example("seed_arm")


@cache
def seed_arm() -> ArmModel:
    return load_model(SEED_ARM)


def _shoulder():
    return seed_arm().joints[0]


# ----------------------------------------------------------------------------- the 4-row table

# name -> (kp, ki, kd, feedforward); gains from the seed arm's shoulder, the feedforward
# is the seed's rounded constant gravity torque.
def _rows() -> dict[str, tuple[float, float, float, float]]:
    g = _shoulder().gains
    return {
        "p_only": (g.kp, 0.0, 0.0, 0.0),
        "pd": (g.kp, 0.0, g.kd, 0.0),
        "pid": (g.kp, g.ki, g.kd, 0.0),
        "pd_gravity": (g.kp, 0.0, g.kd, SEED_TAU_GRAVITY),
    }


@cache
def table_row(name: str) -> StepSummary:
    """One row of the seed's table: the seed's 1-DOF joint with the shoulder's J and b."""
    kp, ki, kd, ff = _rows()[name]
    drive = _shoulder().drive
    log = seed_joint_simulation(kp, ki, kd, ff, inertia=drive.inertia, viscous=drive.viscous)
    return summarize_step(log)


_SEED_TABLE = {
    "p_only": (78.4275, 11.5725, 69.8285),
    "pd": (84.8720, 5.1280, 0.0000),
    "pid": (90.0718, -0.0718, 4.7486),
    "pd_gravity": (90.0000, -0.0000, 0.6777),
}
_LABEL = {"p_only": "P only", "pd": "PD", "pid": "PID", "pd_gravity": "PD+gravity"}


def _register_table() -> None:
    for name, (final, err, over) in _SEED_TABLE.items():
        label = _LABEL[name]
        for key, seed, attr, what in (
            ("final", final, "final_deg", "final angle"),
            ("error", err, "error_deg", "steady-state error"),
            ("overshoot", over, "overshoot_deg", "overshoot"),
        ):
            figure(f"pid.table.{name}.{key}", seed=seed, digits=4,
                   description=f"{label}: {what} after 2 s toward 90°, degrees")(
                lambda n=name, a=attr: getattr(table_row(n), a))


_register_table()


@figure("pid.prose.pd_short", seed=5.13, digits=2,
        description="PD stops this many degrees short of 90°")
def pd_short() -> float:
    return table_row("pd").error_deg


@figure("pid.prose.pid_error", seed=0.07, digits=2,
        description="PID: steady-state error drops to this many degrees (magnitude)")
def pid_error() -> float:
    return abs(table_row("pid").error_deg)


@figure("pid.prose.pid_overshoot", seed=4.75, digits=2, description="PID overshoot, degrees")
def pid_overshoot() -> float:
    return table_row("pid").overshoot_deg


@figure("pid.prose.pd_gravity_overshoot", seed=0.68, digits=2,
        description="PD+gravity: the simulation's overshoot, degrees")
def pd_gravity_overshoot() -> float:
    return table_row("pd_gravity").overshoot_deg


# ----------------------------------------------------------------------------- PD by hand


def pd_static_error() -> float:
    """e = τ_g / Kp (rad) with the shoulder's exact horizontal gravity torque (1.7903 N·m).

    The seed's 5.129° comes from this exact torque: its rounded 1.79 N·m gives 5.128°.
    """
    tau_g = float(gravity_torque(seed_arm(), np.zeros(seed_arm().n))[0])
    return tau_g / _shoulder().gains.kp


@figure("pid.pd.static_error_rad", seed=0.0895, digits=4,
        description="PD steady-state error from Kp·e = τ_g, rad")
def pd_static_error_rad() -> float:
    return pd_static_error()


@figure("pid.pd.static_error_deg", seed=5.129, digits=3,
        description="PD steady-state error from Kp·e = τ_g, degrees")
def pd_static_error_deg() -> float:
    return math.degrees(pd_static_error())


@figure("pid.pd.tip_sag_m", seed=0.0313, digits=4,
        description="tip sag e × reach (0.35 m), m")
def tip_sag_m() -> float:
    return pd_static_error() * seed_arm().reach


@figure("pid.pd.tip_sag_mm", seed=31.3, digits=1, description="tip sag, mm")
def tip_sag_mm() -> float:
    return 1000.0 * pd_static_error() * seed_arm().reach


@figure("pid.pd.tip_sag_mm_rounded", seed=31.0, digits=0, description="'it sags 31 millimeters'")
def tip_sag_mm_rounded() -> float:
    return 1000.0 * pd_static_error() * seed_arm().reach


def damping_ratio() -> float:
    """ζ = (Kd + b) / (2·√(Kp·J)) of the shoulder without gravity."""
    j = _shoulder()
    return (j.gains.kd + j.drive.viscous) / (2.0 * math.sqrt(j.gains.kp * j.drive.inertia))


def predicted_overshoot() -> float:
    """exp(−πζ/√(1−ζ²)): fractional overshoot of the underdamped second-order step."""
    z = damping_ratio()
    return math.exp(-math.pi * z / math.sqrt(1.0 - z * z))


@figure("pid.pd_gravity.damping_numerator", seed=1.05, digits=2, description="Kd + b")
def damping_numerator() -> float:
    j = _shoulder()
    return j.gains.kd + j.drive.viscous


@figure("pid.pd_gravity.damping_denominator", seed=1.2649, digits=4,
        description="2·√(Kp·J)")
def damping_denominator() -> float:
    j = _shoulder()
    return 2.0 * math.sqrt(j.gains.kp * j.drive.inertia)


@figure("pid.pd_gravity.damping_ratio", seed=0.830, digits=3,
        description="damping ratio ζ = (Kd + b)/(2√(Kp·J))")
def damping_ratio_figure() -> float:
    return damping_ratio()


@figure("pid.pd_gravity.predicted_overshoot_percent", seed=0.9, tolerance=0.05,
        description="theoretical overshoot at ζ = 0.83, percent ('about 0.9 percent')")
def predicted_overshoot_percent() -> float:
    return 100.0 * predicted_overshoot()


@figure("pid.pd_gravity.predicted_overshoot_deg", seed=0.84, digits=2,
        description="theoretical overshoot on a 90° move, degrees")
def predicted_overshoot_deg() -> float:
    return 90.0 * predicted_overshoot()


# ----------------------------------------------------------------------------- encoder noise


@figure("pid.derivative_noise.counts", seed=4096, digits=0,
        description="12-bit encoder: counts per revolution")
def encoder_counts() -> float:
    return _shoulder().encoder.counts


@figure("pid.derivative_noise.resolution_deg", seed=0.0879, digits=4,
        description="one encoder count, degrees")
def encoder_resolution_deg() -> float:
    return math.degrees(_shoulder().encoder.resolution)


@figure("pid.derivative_noise.one_count_deg_s", seed=17.6, digits=1,
        description="one count differentiated at the 200 Hz control rate, °/s")
def one_count_velocity() -> float:
    return math.degrees(_shoulder().encoder.resolution) / seed_arm().control.dt


# ----------------------------------------------------------------------------- gravity table

_GRAVITY_TABLE = {
    (0, 0): 1.7903,
    (30, 0): 1.5505,
    (60, 0): 0.8952,
    (90, 0): 0.0000,
    (0, 45): 1.5964,
    (0, 90): 1.1282,
}


def shoulder_gravity(shoulder_deg: float, elbow_deg: float) -> float:
    """τ_g at the shoulder of the seed arm (N·m); the elbow angle is relative."""
    q = np.radians([shoulder_deg, elbow_deg])
    return float(gravity_torque(seed_arm(), q)[0])


for (_s, _e), _seed in _GRAVITY_TABLE.items():
    figure(f"dynamics.gravity.shoulder.q{_s}_{_e}", seed=_seed, digits=4,
           description=f"shoulder gravity torque at ({_s}°, {_e}°), N·m")(
        lambda s=_s, e=_e: shoulder_gravity(s, e))
