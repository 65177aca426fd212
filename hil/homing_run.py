"""Homing on the emulated board with the arm at its pins, against the prediction.

:func:`home_on_pins` builds the model's firmware with the probe link hook
(``firmware/test/runtime_probe.c``, ``PROBE_HOME_AT``: ``HOME`` at a tick), runs it on
the emulated Uno against the plant with its limit switches and hard stops
(:class:`armloop.hil.cosim.PinPlant`), runs the integer reference on the same plant with the
firmware's own tick timing (:func:`armloop.hil.prediction.predict`), and returns both with
the homing's outcome: the tick the joint was found, the firmware's count there and the
true angle, so a test can say "within one encoder count of the true zero".
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.homing import ACTION_SEARCH
from armloop.hil.cosim import CosimResult, LimitSwitch, cosimulate
from armloop.hil.prediction import ProbeDriver, predict
from armloop.hil.runtime_sim import build_probe, parse_probe
from armloop.hil.scenarios import compare
from armloop.host.model.arm import ArmModel
from armloop.host.model.plant import HardStop


@dataclass
class HomingRun:
    """The emulated run, its prediction and what the homing gave."""

    emulated: CosimResult
    predicted: CosimResult
    home_result: int | None  # the firmware's rt_cmd_home status
    final_state: str
    final_fault: int
    homed: int  # the reference's homed bits at the end
    found_tick: int | None  # the first tick whose state is HOLD after HOMING
    count_error: list[float]  # per joint: firmware count - true angle (counts), at the end
    mismatches: dict[str, Any]  # armloop.hil.scenarios.compare of the two runs

    def as_dict(self) -> dict[str, Any]:
        return {"home_result": self.home_result, "final_state": self.final_state,
                "final_fault": self.final_fault, "homed": self.homed,
                "found_tick": self.found_tick, "count_error": self.count_error,
                "mismatches": self.mismatches}


def home_on_pins(model: ArmModel, q0: Sequence[float], seconds: float, joints: int = 1,
                 switches: Sequence[LimitSwitch | tuple] = (),
                 hard_stops: Sequence[HardStop | tuple] = (), home_at: int = 5,
                 board: str = "uno") -> HomingRun:
    """HOME ``joints`` (bits, a search) at tick ``home_at`` of a run of ``seconds`` from the
    power-up pose ``q0`` (rad)."""
    rate = model.control.rate_hz
    ticks = max(home_at + 2, round(seconds * rate))
    defines = {"PROBE_HOME_AT": home_at, "PROBE_HOME_JOINTS": joints,
               "PROBE_HOME_ACTION": ACTION_SEARCH}
    with tempfile.TemporaryDirectory(prefix="armloop-homing-") as tmp:
        log = Path(tmp) / "uart.bin"
        fw = build_probe(model, ticks, None, trace=True, board=board, defines=defines)
        emulated = cosimulate(model, fw.elf, ticks + 10, board=board, q0=q0, uart_log=log,
                              switches=switches, hard_stops=hard_stops)
        rec = parse_probe(log.read_bytes(), model.n)
    emulated.tick_state = [t[1] for t in rec.trace]
    emulated.tick_setpoint_q8 = np.array([t[3] for t in rec.trace], dtype=np.int64)
    driver = ProbeDriver(home_at=(home_at, joints, ACTION_SEARCH))
    predicted = predict(model, len(emulated.tick_duty), emulated.first_tick_cycle,
                        emulated.tick_delay, driver, q0=q0, switches=switches,
                        hard_stops=hard_stops, board=board)
    mism = compare(emulated, predicted)
    states = predicted.tick_state
    found = next((k for k in range(1, len(states)) if states[k - 1] == "HOMING"
                  and states[k] != "HOMING"), None)
    # the firmware's pose at the end against the arm's true angle
    cpr = np.array([j.encoder.counts / (2 * math.pi) for j in model.joints])
    fw_counts = np.array(rec.status.q_meas, dtype=float)
    true_q = np.asarray(emulated.q[-1])
    err = (fw_counts - true_q * cpr).tolist()
    return HomingRun(emulated, predicted, rec.home_result, rec.status.state, rec.status.fault,
                     int(predicted.status["homed"]), found, err, mism)


__all__ = ["HomingRun", "home_on_pins"]
