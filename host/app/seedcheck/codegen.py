"""Seed figures reproduced by the generated fixed-point code's integer reference:
the gravity table from the Q15 table cosine and the quantised coefficients."""

from __future__ import annotations

import math
from functools import cache

from armloop.codegen.intref import error_budgets, gravity, q8_from_rad
from armloop.codegen.quantize import Formats, quantize
from armloop.host.app.seedcheck import figure
from armloop.host.model.arm import load_model
from armloop.host.model.resources import example

SEED_ARM = example("seed_arm")


@cache
def _formats() -> Formats:
    return quantize(load_model(SEED_ARM))


def _gravity_nm(shoulder_deg: float, elbow_deg: float, joint: int) -> float:
    f = _formats()
    q8 = [q8_from_rad(j, math.radians(v))
          for j, v in zip(f.joints, (shoulder_deg, elbow_deg), strict=True)]
    return gravity(f, q8)[joint] * f.torque_lsb


_TABLE = {  # (shoulder°, elbow°): (shoulder N·m, elbow N·m), the seed's table
    (0, 0): (1.7903, 0.6622),
    (30, 0): (1.5505, 0.5735),
    (60, 0): (0.8952, 0.3311),
    (0, 45): (1.5964, 0.4682),
    (0, 90): (1.1282, 0.0),
}


def _tolerance(joint: int) -> float:
    """Half a unit of the seed's 4th decimal plus the format's derived gravity budget."""

    model = load_model(SEED_ARM)
    return 0.5e-4 + error_budgets(model, _formats())["gravity"][joint]


def _register(pose: tuple[int, int], joint: int, value: float) -> None:
    name = ("shoulder", "elbow")[joint]

    @figure(f"armloop.codegen.gravity_int.{name}_{pose[0]}_{pose[1]}", seed=value,
            tolerance=_tolerance(joint),
            description=f"fixed-point gravity of the {name} at shoulder {pose[0]}°, elbow "
            f"{pose[1]}° (N·m, the generated C's integer reference; tolerance: seed "
            "rounding + the Q-format budget)")
    def _value() -> float:
        return _gravity_nm(pose[0], pose[1], joint)


for _pose, _vals in _TABLE.items():
    for _j, _v in enumerate(_vals):
        _register(_pose, _j, _v)
