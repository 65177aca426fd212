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
before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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


__all__ = ["SOUND", "Wiring"]
