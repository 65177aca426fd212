"""Plain helpers several test files share: the example arms, a model builder and its
mutations, and a raw pty pair."""

from __future__ import annotations

import copy
import os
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
