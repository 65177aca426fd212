"""Wiring faults between the board and the arm, as the pins see them.

A :class:`Wiring` describes what is wrong with the cables of an otherwise sound arm;
:class:`armloop.hil.cosim.PinPlant` applies it, so the emulated board
(:func:`armloop.hil.cosim.cosimulate`, :func:`armloop.hil.session.run_session`) and its
Python prediction (:func:`armloop.hil.prediction.predict`,
:func:`armloop.hil.session.predict_session`) see the same faulty arm:

* ``reversed_motor``: the joints whose motor leads are swapped; the drive delivers the
  negated torque (the H-bridge's direction pin means the opposite turn).
* ``dead_encoder``: the joints whose sensor goes dead at ``dead_at`` (s from power-up):
  from then on the value the board reads stays what it was at ``dead_at`` (a quadrature
  encoder unplugged gives no more edges; a potentiometer's reading freezes).

A joint held still by an obstacle is :class:`armloop.host.model.closed_loop.Block`, as
before. What the board's drive watch makes of each fault, and within which time and
excursion, is derived in docs/safety.md ("Wiring faults on the emulated board") and
computed here (:func:`runaway_bound`, :func:`tracking_stop_bound`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from armloop.codegen.monitor import RUNAWAY_TICKS, tracking_error
from armloop.host.model.arm import ArmModel
from armloop.host.model.dynamics import gravity_torque, mass_matrix
from armloop.host.model.errors import ArmloopError


@dataclass(frozen=True)
class Wiring:
    """Wiring faults (joint indices from 0); the default is a sound arm."""

    reversed_motor: tuple[int, ...] = ()
    dead_encoder: tuple[int, ...] = ()
    dead_at: float = 0.0  # s from power-up

    def __post_init__(self) -> None:
        object.__setattr__(self, "reversed_motor", tuple(int(j) for j in self.reversed_motor))
        object.__setattr__(self, "dead_encoder", tuple(int(j) for j in self.dead_encoder))
        if not (math.isfinite(self.dead_at) and self.dead_at >= 0):
            raise ArmloopError(f"wiring: dead_at must be a time >= 0 s, not {self.dead_at}")

    def check(self, n: int) -> Wiring:
        """``self`` if every joint index is one of an ``n``-joint arm's."""
        for what, joints in (("reversed_motor", self.reversed_motor),
                             ("dead_encoder", self.dead_encoder)):
            bad = [j for j in joints if not 0 <= j < n]
            if bad:
                raise ArmloopError(f"wiring: {what} joint {bad[0]} out of range 0..{n - 1}")
        return self

    @property
    def faulty(self) -> bool:
        return bool(self.reversed_motor or self.dead_encoder)

    def torque_sign(self, n: int) -> np.ndarray:
        """Per joint, the sign the drive gives the commanded torque (−1 reversed)."""
        return np.array([-1.0 if i in self.reversed_motor else 1.0 for i in range(n)])


SOUND = Wiring()


# ----------------------------------------------------------------------------- bounds


def peak_acceleration(model: ArmModel, joint: int, samples: int = 17) -> float:
    """A bound A (rad/s²) on ``joint``'s acceleration while every drive delivers up to its
    torque limit, gravity adding to it: the largest ``|(M⁻¹)_j·|·(τ_lim + |g|)`` over a grid of
    the joint ranges (``samples`` per joint, at most 4,096 poses), 5 % added for the poses
    between the grid's."""
    lo = np.array([j.limits.q_min for j in model.joints])
    hi = np.array([j.limits.q_max for j in model.joints])
    lim = np.array([j.drive.torque_limit for j in model.joints])
    per = max(2, min(samples, int(round(4096 ** (1.0 / model.n)))))
    axes = [np.linspace(a, b, per) for a, b in zip(lo, hi, strict=True)]
    best = 0.0
    for q in np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, model.n):
        row = np.abs(np.linalg.inv(mass_matrix(model, q))[joint])
        best = max(best, float(row @ (lim + np.abs(gravity_torque(model, q)))))
    return 1.05 * best


@dataclass(frozen=True)
class RunawayBound:
    """How far a reversed drive can take joint ``joint`` before its cut takes effect
    (:func:`runaway_bound`); angles in rad, speeds in rad/s."""

    joint: int
    error: float  # E, the watch's following-error bound
    count: float  # one count of the joint's sensor
    accel: float  # A, :func:`peak_acceleration`
    dt: float
    speed: float  # bound on the speed at the latch
    excursion: float  # bound on the motion from where the runaway began, until the cut


def runaway_bound(model: ArmModel, joint: int) -> RunawayBound:
    """The excursion bound of a reversed motor on ``joint`` (docs/safety.md, "Wiring faults
    on the emulated board").

    The runaway starts at rest on its setpoint (the boot hold, or a hold before a move)
    and speeds up as it goes (the drive pushes it on), with ``|q̈| ≤ A``. While the error
    ``e = q_des − q`` is within E the joint has moved at most ``d₁ = E + c/2`` (c one count;
    a setpoint moving the other way only makes the error grow sooner). RUNAWAY latches on
    the :data:`~armloop.codegen.monitor.RUNAWAY_TICKS`-th tick whose count moved against
    the torque: while the joint is slower than a count a tick that is at most
    ``RUNAWAY_TICKS + 1`` counts further, once faster ``RUNAWAY_TICKS`` ticks of travel, so
    ``d_R ≤ d₁ + (R + 1)·c + R·v·dt`` at the latch, with ``v² ≤ 2·A·d_R``. The cut takes
    effect with the next tick's duty, before the tick after it starts: two more ticks,
    ``2·v·dt + 2·A·dt²``.
    """
    j = model.joints[joint]
    e = tracking_error(j, model.control.rate_hz)
    c = 2 * math.pi / j.encoder.counts
    a = peak_acceleration(model, joint)
    dt = model.control.dt
    r = RUNAWAY_TICKS
    d0 = e + 0.5 * c + (r + 1) * c
    # v² = 2·A·(d0 + r·v·dt): the larger root
    v = r * a * dt + math.sqrt((r * a * dt) ** 2 + 2 * a * d0)
    return RunawayBound(joint, e, c, a, dt, v, d0 + (r + 2) * v * dt + 2 * a * dt ** 2)


def tracking_stop_bound(error: float, e0: float, speed: float, track_ticks: int,
                        dt: float) -> float:
    """Latest time (s) after a joint stops following a setpoint that moves at ``speed`` or
    faster (rad/s) at which TRACKING begins its stop: the error, ``e0`` when the joint
    stopped (rad), passes ``error`` within ``(error − e0)/speed`` and one tick for where the
    tick falls; the stop begins on the ``track_ticks``-th tick beyond it."""
    return max(0.0, error - e0) / speed + (track_ticks + 1) * dt


__all__ = ["SOUND", "RunawayBound", "Wiring", "peak_acceleration", "runaway_bound",
           "tracking_stop_bound"]
