"""Plain helpers several test files share: the example arms, a model builder and its
mutations, and a raw pty pair."""

from __future__ import annotations

import copy
import os
import random
import tomllib
import tty

from armloop.host.model.arm import ArmModel, model_from_dict
from armloop.host.model.resources import example, examples_dir

EXAMPLES = examples_dir()
SEED_ARM = example("seed_arm")
SIX_ARM = example("six_joint_arm")


def seed_arm_dict() -> dict:
    """The seed arm as a plain dict, to modify in tests."""
    return tomllib.loads(SEED_ARM.read_text())


def build_model(mutate=None) -> ArmModel:
    """The seed arm, optionally changed by ``mutate(dict)`` first."""
    data = copy.deepcopy(seed_arm_dict())
    if mutate is not None:
        mutate(data)
    return model_from_dict(data, "test.toml")


def set_key(path, value):
    """A ``mutate`` for :func:`build_model` that sets the key at ``path`` to ``value``."""
    def mutate(d):
        node = d
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return mutate


def raw_pty() -> tuple[int, int, str]:
    """A pty pair in raw mode (no echo, no line editing): master, slave and the slave's name."""
    m, s = os.openpty()
    tty.setraw(s)
    tty.setraw(m)
    return m, s, os.ttyname(s)


def generated_arm(seed: int, joints: int | None = None) -> ArmModel:
    """A seeded arm unlike the examples: 1-4 joints (or ``joints``), mixed encoders
    (quadrature of 10-16 bits, 10-bit potentiometers), asymmetric limits, rates from 100 Hz
    to 1 kHz, limits, masses and gains spread over decades."""
    rng = random.Random(seed)
    n = joints or rng.randint(1, 4)
    out = []
    for i in range(n):
        lo = -rng.uniform(20.0, 170.0)
        hi = rng.uniform(20.0, 170.0)
        quad = rng.random() < 0.75
        torque = rng.uniform(0.5, 30.0)
        out.append({
            "name": f"j{i}",
            "link": {"length": rng.uniform(0.05, 0.5), "mass": rng.uniform(0.02, 2.0)},
            "limits": {"position_min_deg": lo, "position_max_deg": hi,
                       "v_max": rng.uniform(0.2, 6.0), "a_max": rng.uniform(0.5, 40.0),
                       "j_max": rng.uniform(5.0, 400.0)},
            "drive": {"inertia": rng.uniform(0.002, 0.3), "viscous": rng.uniform(0.0, 0.5),
                      "torque_limit": torque},
            "encoder": ({"kind": "quadrature", "bits": rng.randint(10, 16)} if quad
                        else {"kind": "potentiometer", "bits": 10}),
            "gains": {"kp": rng.uniform(2.0, 200.0), "ki": rng.uniform(0.0, 20.0),
                      "kd": rng.uniform(0.0, 5.0), "i_limit": torque / 2},
        })
    data = {"name": f"generated-{seed}", "tip": {"gripper_mass": rng.uniform(0.0, 0.3)},
            "control": {"rate_hz": rng.choice([100.0, 200.0, 500.0, 1000.0])}, "joint": out}
    return model_from_dict(data, f"generated_arm({seed})")
