"""Plain helpers several test files share: the example arms, a model builder and its
mutations, a raw pty pair, and `armloop stream` in a subprocess against a native board."""

from __future__ import annotations

import copy
import os
import queue
import subprocess
import sys
import threading
import time
import tomllib
import tty
from pathlib import Path

import numpy as np

from armloop.codegen.arm_generator import unwired_arm, with_board_pins
from armloop.hil.targets import native_board
from armloop.host.link.messages import State
from armloop.host.model.arm import ArmModel, model_from_dict
from armloop.host.model.resources import example, examples_dir

EXAMPLES = examples_dir()
SEED_ARM = example("seed_arm")
SIX_ARM = example("six_joint_arm")
#: The installed command beside this interpreter.
ARMLOOP = Path(sys.executable).with_name("armloop")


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
    """The product's seeded arm (``armloop.codegen.arm_generator.unwired_arm``), no pins."""
    return unwired_arm(seed, joints)


def six_arm_first_joints(n: int) -> ArmModel:
    """The six-joint example arm cut to its first ``n`` joints (a model of its own)."""
    data = tomllib.loads(SIX_ARM.read_text())
    data["joint"] = data["joint"][:n]
    return model_from_dict(data, f"six_joint_arm.toml (first {n} joints)")


def on_uno_pins(model: ArmModel) -> ArmModel:
    """``model`` (at most four joints) wired to the Uno's pins by the product's wiring
    (``armloop.codegen.arm_generator.with_board_pins``)."""
    return with_board_pins(model, "uno")


class StreamProcess:
    """`armloop stream` 0 -> 120° on ``port`` in a subprocess; stderr read line by line."""

    def __init__(self, port: str) -> None:
        self.proc = subprocess.Popen(
            [str(ARMLOOP), "stream", str(SEED_ARM), "--port", port, "--from", "0,0",
             "--to", "120,0", "--deg"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.err.append(line)
            self.lines.put(line)

    def wait_line(self, text: str, timeout: float = 10.0) -> str:
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                raise AssertionError(f"no line with {text!r}; stderr: {''.join(self.err)}"
                                     ) from None
            if text in line:
                return line

    def finish(self, timeout: float = 30.0) -> tuple[int, str, str]:
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        out = self.proc.stdout.read()  # stderr is the reader thread's
        self._reader.join(5)
        return self.proc.returncode, out, "".join(self.err)


def wait_running(rec: Path, timeout: float = 60.0, after_s: float = 0.4) -> None:
    """Until the board has been in RUN for ``after_s`` (at 200 Hz)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        r = native_board.read_record(rec, 2)
        if np.count_nonzero(r["state"] == State.RUN) >= after_s * 200:
            return
        time.sleep(0.02)
    raise AssertionError("the board never ran the move")
