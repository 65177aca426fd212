"""Plain helpers several test files share: the example arms, a model builder and its
mutations, a raw pty pair, and `armloop stream` in a subprocess against a native board."""

from __future__ import annotations

import copy
import os
import queue
import random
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


def generated_arm_data(seed: int, joints: int | None = None) -> dict:
    """The arms the scenario tests picked their seeds from, as the plain dict a TOML file
    holds (quadrature of 10-16 bits homed at rest at 0°, 10-bit potentiometers, 1-4 joints,
    100 Hz to 1 kHz, gains spread over decades). New tests take :func:`generated_arm`, the
    product's generator."""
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
        if quad:  # the user's statement that the joint powers up at rest at 0°
            out[-1]["homing"] = {"method": "rest"}
    data = {"name": f"generated-{seed}", "tip": {"gripper_mass": rng.uniform(0.0, 0.3)},
            "control": {"rate_hz": rng.choice([100.0, 200.0, 500.0, 1000.0])}, "joint": out}
    return data


#: Uno wiring for the first three joints of any arm: (quadrature A, B, potentiometer, PWM,
#: dir); the third on Timer2's OC2B (D3)
UNO_JOINT_PINS = ((2, 4, "A2", 5, 7), ("A0", "A1", "A3", 6, 8), (12, 13, "A4", 3, 11))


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


def uno_pins_data(data: dict) -> dict:
    """:func:`on_uno_pins` on an arm's plain dict (at most two joints): a copy with
    ``[joint.pins]``."""
    data = copy.deepcopy(data)
    if len(data["joint"]) > len(UNO_JOINT_PINS):
        raise ValueError(f"{len(data['joint'])} joints: the test wiring covers "
                         f"{len(UNO_JOINT_PINS)}")
    for j, (a, b, pot, pwm, dr) in zip(data["joint"], UNO_JOINT_PINS, strict=False):
        j["pins"] = ({"analog": pot, "pwm": pwm, "dir": dr}
                     if j["encoder"]["kind"] == "potentiometer"
                     else {"encoder_a": a, "encoder_b": b, "pwm": pwm, "dir": dr})
    return data


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def _toml_table(lines: list[str], prefix: str, table: dict) -> None:
    for k, v in table.items():
        if not isinstance(v, dict) and not (isinstance(v, list) and v
                                            and isinstance(v[0], dict)):
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in table.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            lines += ["", f"[{name}]"]
            _toml_table(lines, name + ".", v)
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines += ["", f"[[{name}]]"]
                _toml_table(lines, name + ".", item)


def write_arm_toml(data: dict, path: Path) -> Path:
    """An arm's plain dict (nested tables, ``joint`` an array of tables) as a TOML file."""
    lines: list[str] = []
    _toml_table(lines, "", data)
    path.write_text("\n".join(lines) + "\n")
    assert model_from_dict(tomllib.loads(path.read_text()), str(path)) is not None
    return path
