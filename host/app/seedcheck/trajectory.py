"""Seed figures of the trajectory sections: trapezoid, quintic, and their comparison.

Every value is measured on a planned profile: segment times from the planner,
table rows by sampling at the printed times, peaks by dense sampling.
"""

from __future__ import annotations

import math

import numpy as np

from armloop.host.app.seedcheck import figure
from armloop.host.model.trajectory.quintic import plan_quintic, quintic
from armloop.host.model.trajectory.trapezoid import TrapezoidProfile, plan_trapezoid

DQ = math.radians(90.0)  # the seed's shoulder move, rad
V_MAX, A_MAX = 1.0, 2.0  # rad/s, rad/s²
QUINTIC_T = 2.0  # s, the seed's quintic example

_DENSE = 200_001  # samples for measured peaks: step T/2e5, peak error ~ (step)² · curvature


def _trapezoid() -> TrapezoidProfile:
    return plan_trapezoid(0.0, DQ, V_MAX, A_MAX)


def _peak(samples: np.ndarray) -> float:
    return float(np.max(np.abs(samples)))


def _argmax_tau(values: np.ndarray, t: np.ndarray, duration: float, first: bool) -> float:
    """Normalised time of the largest value, in the first or second half of the move."""
    half = t <= duration / 2.0 if first else t > duration / 2.0
    i = int(np.argmax(np.where(half, values, -np.inf)))
    return float(t[i] / duration)


# ----------------------------------------------------------------------------- trapezoid

figure("trapezoid.accel_time", seed=0.5, description="90° at v 1, a 2: accel phase (s)",
       digits=4)(lambda: _trapezoid().t_acc)
figure("trapezoid.cruise_time", seed=1.0708, description="90° at v 1, a 2: cruise phase (s)",
       digits=4)(lambda: _trapezoid().t_cruise)
figure("trapezoid.decel_time", seed=0.5, description="90° at v 1, a 2: decel phase (s)",
       digits=4)(lambda: _trapezoid().t_decel)
figure("trapezoid.total_time", seed=2.0708, description="90° at v 1, a 2: total (s)",
       digits=4)(lambda: _trapezoid().duration)

_TRAP_TABLE = (  # t (s), q (deg), v (rad/s) as printed
    (0.0, 0.0, 0.0),
    (0.25, 3.5810, 0.5),
    (0.5, 14.3239, 1.0),
    (1.0, 42.9718, 1.0),
    (1.5708, 75.6763, 0.99999),
    (2.0708, 90.0, 0.0),
)


def _trap_row(t: float, k: int) -> float:
    return float(_trapezoid().sample(np.array([t]))[k][0])


for _t, _q, _v in _TRAP_TABLE:
    figure(f"trapezoid.table.q@{_t:g}", seed=_q, description=f"trapezoid q at t={_t:g} s (deg)",
           digits=4)(lambda t=_t: math.degrees(_trap_row(t, 0)))
    figure(f"trapezoid.table.v@{_t:g}", seed=_v,
           description=f"trapezoid v at t={_t:g} s (rad/s)", digits=5)(
        lambda t=_t: _trap_row(t, 1))


def _triangle() -> TrapezoidProfile:
    return plan_trapezoid(0.0, 0.2, V_MAX, A_MAX)


@figure("trapezoid.triangle.peak_v", seed=0.6325, digits=4,
        description="0.2 rad move: triangular, peak velocity (rad/s)")
def _triangle_peak_v() -> float:
    p = _triangle()
    t = np.linspace(0.0, p.duration, _DENSE)
    return _peak(p.sample(t)[1])


@figure("trapezoid.triangle.total_time", seed=0.6325, digits=4,
        description="0.2 rad move: triangular, total time (s)")
def _triangle_total() -> float:
    return _triangle().duration


# ----------------------------------------------------------------------------- quintic


def _seed_quintic():
    return quintic(0.0, DQ, QUINTIC_T)


for _k, _c in enumerate((0.0, 0.0, 0.0, 1.963495, -1.472622, 0.294524)):
    figure(f"quintic.coef.a{_k}", seed=_c, digits=6,
           description=f"quintic 90° in 2 s: coefficient a{_k}")(
        lambda k=_k: float(_seed_quintic().coefficients[k]))

_QUINTIC_TABLE = (  # t (s), q (deg), v (rad/s), a (rad/s²) as printed
    (0.0, 0.0, 0.0, 0.0),
    (0.5, 9.3164, 0.82835, 2.20893),
    (1.0, 45.0, 1.47262, 0.0),
    (1.5, 80.6836, 0.82835, -2.20893),
    (2.0, 90.0, 0.0, 0.0),
)


def _quintic_row(t: float, k: int) -> float:
    return float(_seed_quintic().sample(np.array([t]))[k][0])


for _t, _q, _v, _a in _QUINTIC_TABLE:
    figure(f"quintic.table.q@{_t:g}", seed=_q, digits=4,
           description=f"quintic q at t={_t:g} s (deg)")(
        lambda t=_t: math.degrees(_quintic_row(t, 0)))
    figure(f"quintic.table.v@{_t:g}", seed=_v, digits=5,
           description=f"quintic v at t={_t:g} s (rad/s)")(lambda t=_t: _quintic_row(t, 1))
    figure(f"quintic.table.a@{_t:g}", seed=_a, digits=5,
           description=f"quintic a at t={_t:g} s (rad/s²)")(lambda t=_t: _quintic_row(t, 2))


def _quintic_dense():
    p = _seed_quintic()
    t = np.linspace(0.0, p.duration, _DENSE)
    _, v, a, _ = p.sample(t)
    return p, t, v, a


@figure("quintic.max_v", seed=1.472622, digits=6,
        description="quintic 90° in 2 s: largest velocity, sampled (rad/s)")
def _quintic_max_v() -> float:
    return _peak(_quintic_dense()[2])


@figure("quintic.max_a", seed=2.267249, digits=6,
        description="quintic 90° in 2 s: largest acceleration, sampled (rad/s²)")
def _quintic_max_a() -> float:
    return _peak(_quintic_dense()[3])


@figure("quintic.peak_v_tau", seed=0.5, digits=4,
        description="quintic: normalised time of the velocity peak")
def _quintic_peak_v_tau() -> float:
    p, t, v, _ = _quintic_dense()
    return float(t[int(np.argmax(v))] / p.duration)


@figure("quintic.peak_a_tau1", seed=0.2113, digits=4,
        description="quintic: normalised time of the acceleration peak")
def _quintic_peak_a_tau1() -> float:
    p, t, _, a = _quintic_dense()
    return _argmax_tau(a, t, p.duration, first=True)


@figure("quintic.peak_a_tau2", seed=0.7887, digits=4,
        description="quintic: normalised time of the deceleration peak")
def _quintic_peak_a_tau2() -> float:
    p, t, _, a = _quintic_dense()
    return _argmax_tau(-a, t, p.duration, first=False)


# ----------------------------------------------------------------------------- comparison


def _quintic_same_time():
    p = quintic(0.0, DQ, _trapezoid().duration)
    t = np.linspace(0.0, p.duration, _DENSE)
    return p.sample(t)


def _trapezoid_dense():
    p = _trapezoid()
    return p.sample(np.linspace(0.0, p.duration, _DENSE))


@figure("compare.trapezoid_peak_v_same_time", seed=1.0, digits=4,
        description="trapezoid 90° in 2.0708 s: largest velocity (rad/s)")
def _cmp_trap_v() -> float:
    return _peak(_trapezoid_dense()[1])


@figure("compare.trapezoid_peak_a_same_time", seed=2.0, digits=4,
        description="trapezoid 90° in 2.0708 s: largest acceleration (rad/s²)")
def _cmp_trap_a() -> float:
    return _peak(_trapezoid_dense()[2])


@figure("compare.quintic_peak_v_same_time", seed=1.4223, digits=4,
        description="quintic 90° in the trapezoid's 2.0708 s: largest velocity (rad/s)")
def _cmp_quintic_v() -> float:
    return _peak(_quintic_same_time()[1])


@figure("compare.quintic_peak_a_same_time", seed=2.1149, digits=4,
        description="quintic 90° in the trapezoid's 2.0708 s: largest acceleration (rad/s²)")
def _cmp_quintic_a() -> float:
    return _peak(_quintic_same_time()[2])


@figure("compare.trapezoid_time_v_capped", seed=2.0708, digits=4,
        description="trapezoid 90°, v capped at 1.0: time needed (s)")
def _cmp_trap_time() -> float:
    return _trapezoid().duration


@figure("compare.quintic_time_v_capped", seed=2.9452, digits=4,
        description="quintic 90°, v capped at 1.0 (a 2.0): shortest time (s)")
def _cmp_quintic_time() -> float:
    return plan_quintic(0.0, DQ, V_MAX, A_MAX).duration
