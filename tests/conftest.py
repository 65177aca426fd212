"""Shared fixtures: the example arms and a model builder for tests."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path

import pytest
from hypothesis import settings

from armloop.host.model.arm import ArmModel, load_model, model_from_dict

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
SEED_ARM = EXAMPLES / "seed_arm.toml"

settings.register_profile("armloop", derandomize=True, deadline=None, max_examples=200)
settings.load_profile("armloop")


def seed_arm_dict() -> dict:
    """The seed arm as a plain dict, to modify in tests."""
    return tomllib.loads(SEED_ARM.read_text())


def build_model(mutate=None) -> ArmModel:
    """The seed arm, optionally changed by ``mutate(dict)`` first."""
    data = copy.deepcopy(seed_arm_dict())
    if mutate is not None:
        mutate(data)
    return model_from_dict(data, "test.toml")


@pytest.fixture(scope="session")
def seed_model() -> ArmModel:
    return load_model(SEED_ARM)
