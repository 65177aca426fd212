"""Shared fixtures (the seed model) and the tool tiers' skip hook.

A test marked ``native``, ``avr``, ``simavr`` or ``board`` (declared in pyproject.toml)
is skipped when its tier's requirements are missing; the reason names what is missing and
the Debian package that brings it. Each tier is checked once per run, at collection.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from ctypes.util import find_library
from pathlib import Path

import pytest
from hypothesis import settings

from armloop.codegen.toolchain import SIMAVR_INCLUDE
from armloop.hil.rig_build import OPTIBOOT_DIR
from armloop.host.link.resets import STATE_ENV
from armloop.host.model.arm import ArmModel, load_model
from tests import generated_tier
from tests.support import SEED_ARM

pytest_plugins = ["pytester"]

settings.register_profile("armloop", derandomize=True, deadline=None, max_examples=200)
settings.load_profile("armloop")

AVR_LIBC_INCLUDE = Path("/usr/lib/avr/include")


def _tool(name: str) -> Callable[[], bool]:
    return lambda: shutil.which(name) is not None


def _file(path: Path) -> Callable[[], bool]:
    return path.exists


# (what, is it there, where it comes from), in the order a tier checks them
GCC = ("gcc", _tool("gcc"), "apt install gcc")
AVR_GCC = ("avr-gcc", _tool("avr-gcc"), "apt install gcc-avr avr-libc")
AVR_LIBC = ("avr-libc headers", _file(AVR_LIBC_INCLUDE / "avr" / "io.h"),
            "apt install gcc-avr avr-libc")
SIMAVR = ("simavr headers and libraries",
          lambda: ((SIMAVR_INCLUDE / "sim_avr.h").exists()
                   and (SIMAVR_INCLUDE / "parts" / "uart_pty.h").exists()
                   and find_library("simavr") is not None),
          "apt install simavr libsimavr-dev libelf-dev avrdude")
LIBELF = ("libelf headers", _file(Path("/usr/include/libelf.h")),
          "apt install simavr libsimavr-dev libelf-dev avrdude")
AVRDUDE = ("avrdude", _tool("avrdude"), "apt install simavr libsimavr-dev libelf-dev avrdude")
OPTIBOOT = ("Optiboot source", _file(OPTIBOOT_DIR / "optiboot.c"), "apt install arduino-core-avr")
PORT = ("ARMLOOP_TEST_PORT", lambda: bool(os.environ.get("ARMLOOP_TEST_PORT")),
        "set ARMLOOP_TEST_PORT=/dev/ttyACM0 to a real board's port")

TIERS = {
    "native": (GCC,),
    "avr": (AVR_GCC, AVR_LIBC),
    # the emulated Uno boots through Optiboot, built from arduino-core-avr's source
    "simavr": (AVR_GCC, AVR_LIBC, GCC, SIMAVR, LIBELF, AVRDUDE, OPTIBOOT),
    "board": (PORT,),
}

_MISSING = pytest.StashKey[dict[str, str]]()


def tier_missing(tier: str) -> str:
    """What ``tier`` lacks on this machine, with how to get it; empty when it has it all."""
    lacking: dict[str, list[str]] = {}
    for what, present, remedy in TIERS[tier]:
        if not present():
            lacking.setdefault(remedy, []).append(what)
    return "; ".join(f"{', '.join(whats)} missing ({remedy})" for remedy, whats in lacking.items())


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark each test of a missing tier skipped: the skip then happens before its fixtures
    build anything, and the report points at the test."""
    checked = config.stash.setdefault(_MISSING, {})
    for item in items:
        reasons = []
        for tier in dict.fromkeys(m.name for m in item.iter_markers() if m.name in TIERS):
            if tier not in checked:
                checked[tier] = tier_missing(tier)
            if checked[tier]:
                reasons.append(f"{tier} tier: {checked[tier]}")
        if reasons:
            item.add_marker(pytest.mark.skip(reason="; ".join(reasons)))


@pytest.fixture(scope="session")
def seed_model() -> ArmModel:
    return load_model(SEED_ARM)


@pytest.fixture(autouse=True)
def board_state(tmp_path_factory, monkeypatch) -> Path:
    """The file in which the host remembers each port's board: one per test (and for the
    commands a test runs in a subprocess), never the user's."""
    path = tmp_path_factory.mktemp("boards") / "boards.json"
    monkeypatch.setenv(STATE_ENV, str(path))
    return path


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    """The generator tier's pass/refuse table, when it ran: printed, and written to
    ``.pytest_cache/generated-arms.md``."""
    runs = sorted(generated_tier.RESULTS, key=lambda r: r.seed)
    if not runs:
        return
    counts = {k: sum(r.result == k for r in runs) for k in ("pass", "refused", "xfail", "FAIL")}
    lines = [f"generated arms: {len(runs)} ("
             + ", ".join(f"{v} {k}" for k, v in counts.items()) + ")",
             generated_tier.TABLE_HEADER, *(r.row() for r in runs)]
    details = ["", "Every stage that did not pass, and the notes, per arm:", ""] + [
        f"- {r.seed}: {note}" for r in runs for note in r.notes]
    path = config.rootpath / ".pytest_cache" / "generated-arms.md"
    path.parent.mkdir(exist_ok=True)
    path.write_text("\n".join(lines + details) + "\n")
    terminalreporter.write_sep("=", "generator tier")
    for line in lines:
        terminalreporter.write_line(line)
    terminalreporter.write_line(f"(written to {path})")
