"""The generator tier: a fixed-seed sample of generated arms through the whole pipeline.

Each arm (``armloop generate-arm``'s generator, :mod:`armloop.codegen.arm_generator`) goes
through plan, generate, build, the native tiers and streams to the native board; the
first :data:`SIMAVR_ARMS` also through ``hil --target simavr`` and ``demo`` (on the
arm's own chip) (tests/generated_tier.py). An arm passes, or is refused
by ``generate``/``build`` with a message; a failure known today is an expected failure
naming its reason; a traceback anywhere, or any other failure, fails the tier.
``ARMLOOP_GENERATED=N`` and ``ARMLOOP_GENERATED_SIMAVR=K`` change the sample's size.
The pass/refuse table is printed at the end of the run and written to
``.pytest_cache/generated-arms.md`` (tests/conftest.py).
"""

from __future__ import annotations

import os
import time

import pytest

from tests import generated_tier
from tests.conftest import tier_missing

ARMS = int(os.environ.get("ARMLOOP_GENERATED", "30"))
SIMAVR_ARMS = int(os.environ.get("ARMLOOP_GENERATED_SIMAVR", "2"))
#: The sample's first seed: seeds are consecutive from here.
FIRST_SEED = 1000


def _simavr_seeds() -> set[int]:
    """The first SIMAVR_ARMS seeds of the sample (the rig runs each arm's own chip, the
    ATmega328P or the ATmega2560)."""
    return set(range(FIRST_SEED, FIRST_SEED + min(ARMS, SIMAVR_ARMS)))


SIMAVR_SEEDS = _simavr_seeds()


@pytest.mark.generated
@pytest.mark.native
@pytest.mark.avr
@pytest.mark.parametrize("seed", range(FIRST_SEED, FIRST_SEED + ARMS))
def test_generated_arm_through_the_pipeline(seed, tmp_path, request):
    simavr = seed in SIMAVR_SEEDS
    if simavr:
        simavr = not tier_missing("simavr")
    t0 = time.monotonic()
    run = generated_tier.run_arm(seed, tmp_path, simavr=simavr)
    run.seconds = time.monotonic() - t0
    generated_tier.RESULTS.append(run)
    if run.result == "FAIL":
        pytest.fail(f"seed {seed} at {run.stage}: {run.reason}", pytrace=False)
    if run.result == "xfail":
        pytest.xfail(f"{run.stage}: {run.reason}")
