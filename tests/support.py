"""Plain helpers several test files share: the example arms and a model builder."""

from __future__ import annotations

import copy
import tomllib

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
