"""The firmware runtime on the emulated ATmega328P (simavr, 16 MHz).

:func:`run` runs a firmware ELF on the HIL rig (``hil/rig``, ELF mode: markers, UART,
and the scripted stimulus of ``hil/rig/stimulus.h``: analog inputs, quadrature pulses,
and a final peek at data-space bytes).
:func:`build_probe` builds the whole firmware of a model with the test link hook
``firmware/test/runtime_probe.c``, which runs a scenario and reports over UART0;
:func:`parse_probe` decodes its records. :func:`measure_isr` builds an N-joint
variant, runs a degree-5 move and returns the ISR cycles, flash and RAM.
"""

from __future__ import annotations

import json
import math
import struct
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen import protocol as P
from armloop.codegen.firmware_build import FIRMWARE_TEST, FirmwareBuild, build_firmware
from armloop.codegen.pieces_fixed import FixedPiece, fd_widths, quantize_trajectory
from armloop.hil.cycles import _RIG_STATUS, F_CPU, SimavrError, Span, rig_spans
from armloop.hil.simavr_rig import run_elf
from armloop.host.model.arm import ArmModel, Safety, model_from_dict
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial

SPAN_TICK = 1  # firmware/src/avr/isr_vector.c: RT_SPAN_TICK
CYCLE_BUDGET_PER_JOINT = 1000
CPU_SHARE_BUDGET = 0.40
#: board state code -> name (the protocol table's)
STATES = {code: name for name, code in P.codes("State").items()}


@dataclass(frozen=True)
class RuntimeRun:
    status: str
    exit_code: int
    cycles: int
    unmatched: int
    spans: dict[int, Span]
    uart: bytes
    peeks: dict[int, int] = field(default_factory=dict)


def run(elf: Path, max_cycles: int, adc: dict[int, int] | None = None,
        quad: Sequence[tuple[str, int, int, int, int, int]] = (),
        peek: Sequence[int] = ()) -> RuntimeRun:
    """Run ``elf`` on the HIL rig until it writes GPIOR2 or reaches ``max_cycles``.

    ``adc``: channel -> millivolts (AVcc = 5000 mV). ``quad``: (port, bit A, bit B,
    steps, period cycles, first cycle), steps negative for backwards; both inputs rest
    high before the first step, A leads B going forward. ``peek``: data-space addresses
    whose bytes are reported at the end. Status "done" (GPIOR2 written, ``exit_code``
    its value), "timeout" (``max_cycles``), "crashed" (or reset by the watchdog),
    "halted" (sleep with interrupts off); spans with their exact cycle sums.
    """

    with tempfile.TemporaryDirectory(prefix="armloop-rt-") as tmp:
        log = Path(tmp) / "uart.bin"
        rep = run_elf(elf, timeout=600.0, max_cycles=max_cycles, uart_log=log,
                      adc=dict(adc or {}), quad=tuple(quad), peek=tuple(peek))
        uart = log.read_bytes() if log.exists() else b""
    spans = rig_spans(rep.spans)
    peeks = {a: v for a, v in rep.peeks.items() if v is not None}
    return RuntimeRun(_RIG_STATUS.get(rep.status, rep.status), int(rep.raw.get("exit_code", 0)),
                      rep.cycles, int(rep.raw.get("unmatched", 0)), spans, uart, peeks)


# ----------------------------------------------------------------------------- probe


@dataclass(frozen=True)
class ProbeStatus:
    tick: int
    cycles_last: int
    cycles_worst: int
    overruns: int
    state: str
    fault: int
    fault_joint: int
    queue_used: int
    reset_cause: int
    encoder_errors: int
    setpoint_q8: tuple[int, ...]
    q_meas: tuple[int, ...]
    duty: tuple[int, ...]
    torque: tuple[int, ...]


@dataclass(frozen=True)
class ProbeRecords:
    trace: list[tuple[int, str, int, tuple[int, ...]]]  # tick, state, traj_next, setpoints
    status: ProbeStatus
    start_result: int | None
    home_result: int | None = None


def parse_probe(uart: bytes, n: int) -> ProbeRecords:
    """Decode the probe's UART records for an ``n``-joint firmware."""
    trace, status, start, home = [], None, None, None
    pos = 0
    try:
        while True:
            tag = uart[pos:pos + 1]
            pos += 1
            if tag == b"T":
                tick, state, traj = struct.unpack_from("<IBI", uart, pos)
                sp = struct.unpack_from(f"<{n}i", uart, pos + 9)
                pos += 9 + 4 * n
                trace.append((tick, STATES.get(state, str(state)), traj, sp))
            elif tag == b"R":
                start = uart[pos]
                pos += 1
            elif tag == b"H":
                home = uart[pos]
                pos += 1
            elif tag == b"S":
                head = struct.unpack_from("<IIIHBBBBBB", uart, pos)
                pos += 20
                sp = struct.unpack_from(f"<{n}i", uart, pos)
                qm = struct.unpack_from(f"<{n}i", uart, pos + 4 * n)
                du = struct.unpack_from(f"<{n}h", uart, pos + 8 * n)
                tq = struct.unpack_from(f"<{n}i", uart, pos + 10 * n)
                pos += 14 * n
                status = ProbeStatus(head[0], head[1], head[2], head[3],
                                     STATES.get(head[4], str(head[4])), *head[5:], sp, qm, du, tq)
            elif tag == b"E":
                break
            else:
                raise SimavrError(f"unexpected probe byte {tag!r} at offset {pos - 1}")
    except (struct.error, IndexError) as e:
        raise SimavrError(f"truncated probe output ({len(uart)} bytes): {e}") from None
    if status is None:
        raise SimavrError("probe output has no status record")
    return ProbeRecords(trace, status, start, home)


def render_move(pieces: Sequence[FixedPiece], n: int) -> str:
    """``probe_move.inc``: the pieces as a PROGMEM table for the probe."""
    rows = []
    for k, p in enumerate(pieces):
        last = 1 if k == len(pieces) - 1 else 0
        joints = []
        for d in p.diffs:
            vals = list(d) + [0] * (6 - len(d))
            joints.append("{" + ", ".join(f"{v}LL" if v != -(1 << 63) else "INT64_MIN"
                                          for v in vals) + "}")
        rows.append(f"    {{{p.start_tick}UL, {p.ticks}u, {p.degree}u, {last}u, "
                    f"{{{', '.join(joints)}}}}},")
    assert all(len(p.diffs) == n for p in pieces)
    return ("static const probe_piece_t probe_pieces[] PROGMEM = {\n" + "\n".join(rows)
            + "\n};\n")


def without_arm(model: ArmModel) -> ArmModel:
    """``model`` for a board with no arm at its pins (the probe's runs): the drive watch
    would rightly see every joint blocked, so its thresholds are set beyond any run's
    (a following error of 100 turns, 1000 s at full torque). Its per-tick cost is the same."""
    safety = Safety(tracking_error=200 * math.pi, tracking_time=1000.0, stuck_time=1000.0)
    return replace(model, joints=tuple(replace(j, safety=safety) for j in model.joints))


def build_probe(model: ArmModel, ticks: int, move: Sequence[FixedPiece] | None = None,
                trace: bool = False, board: str = "uno", defines: dict[str, int] | None = None,
                ) -> FirmwareBuild:
    """The model's firmware for ``board`` with the probe as its link hook."""
    flags = [f"-DPROBE_TICKS={ticks}UL"]
    files = {}
    if move is not None:
        flags.append("-DPROBE_MOVE")
        files["probe_move.inc"] = render_move(move, model.n)
    if trace:
        flags.append("-DPROBE_TRACE")
    flags += [f"-D{k}={v}UL" for k, v in sorted((defines or {}).items())]
    return build_firmware(model, board, extra_sources=[FIRMWARE_TEST / "runtime_probe.c"],
                          extra_flags=flags, name="probe", extra_files=files, link=False)


def run_probe(fw: FirmwareBuild, n: int, seconds: float, **stimulus) -> tuple[RuntimeRun,
                                                                             ProbeRecords]:
    """Run a probe build for at most ``seconds`` of emulated time; it must finish."""
    r = run(fw.elf, int(seconds * F_CPU), **stimulus)
    if r.status != "done":
        raise SimavrError(f"probe did not finish: {r.status} after {r.cycles} cycles")
    return r, parse_probe(r.uart, n)


def run_probe_on_rig(fw: FirmwareBuild, n: int, seconds: float
                     ) -> tuple[dict[int, Span], dict[str, Any], ProbeRecords]:
    """Run a probe build on the HIL rig (``hil/rig``) for at most ``seconds`` of emulated
    time; it must finish. Returns the marker spans, the rig's tick report (period,
    worst/mean cycles, start jitter, latency) and the probe's UART records."""

    with tempfile.TemporaryDirectory(prefix="armloop-rig-") as tmp:
        log = Path(tmp) / "uart.bin"
        rep = run_elf(fw.elf, timeout=600.0, max_cycles=int(seconds * F_CPU), uart_log=log)
        if rep.status != "done":
            raise SimavrError(f"probe did not finish on the rig: {rep.describe()}")
        uart = log.read_bytes()
    spans = rig_spans(rep.spans)
    return spans, dict(rep.tick or {}), parse_probe(uart, n)


# ----------------------------------------------------------------------------- benches


def bench_model(joints: int, rate_hz: float = 1000.0) -> ArmModel:
    """An N-joint arm like the seed's (same links, drives and gains), no pins, powering up
    at rest at 0°."""
    joint = {
        "link": {"length": 0.15, "mass": 0.1},
        "limits": {"position_min_deg": -150.0, "position_max_deg": 150.0, "v_max": 2.0,
                   "a_max": 4.0, "j_max": 20.0},
        "drive": {"inertia": 0.02, "viscous": 0.05, "torque_limit": 8.0},
        "encoder": {"kind": "quadrature", "bits": 12},
        "gains": {"kp": 20.0, "ki": 40.0, "kd": 1.0, "i_limit": 3.0,
                  "derivative_cutoff_hz": 50.0},
        "homing": {"method": "rest"},
    }
    return model_from_dict({
        "name": f"bench-{joints}",
        "tip": {"gripper_mass": 0.05},
        "control": {"rate_hz": rate_hz},
        "joint": [dict(joint, name=f"j{i}") for i in range(joints)],
    })


def poly_move(model: ArmModel, delta: Sequence[float], duration: float, degree: int = 5
              ) -> list[FixedPiece]:
    """Rest-to-rest move from 0 by ``delta`` (rad) as fixed pieces of the given degree.

    Degree 5: the quintic smoothstep; degree 3: the cubic one; others: the cubic
    padded to that degree. Long pieces split by the quantizer's error budget.
    """
    s = {5: [0, 0, 0, 10, -15, 6], 3: [0, 0, 3, -2]}[5 if degree == 5 else 3]
    coeffs = np.array([[dq * c / duration**k for k, c in enumerate(s)] for dq in delta])
    pp = PiecewisePolynomial([FloatPiece(duration, coeffs)])
    cpr = model.joints[0].encoder.counts / (2 * math.pi)
    return quantize_trajectory(pp, cpr, model.control.rate_hz, widths=fd_widths(model))


STAGES = {2: "safety", 3: "setpoints", 4: "control_step", 5: "outputs"}


def measure_isr(joints: int, rate_hz: float = 1000.0, degree: int = 5,
                duration: float = 1.0, stages: bool = False, stop: bool = False
                ) -> dict[str, Any]:
    """Worst/last ISR cycles of an N-joint firmware over a whole degree-``degree`` move.

    The arm is :func:`bench_model` (no pins: the HAL reads and writes RAM at the
    same cost). See :func:`measure_model` for the fields.
    """
    out = measure_model(bench_model(joints, rate_hz), degree, duration, stages, stop)
    out["joints"] = joints
    return out


def measure_model(model: ArmModel, degree: int = 5, duration: float = 1.0,
                  stages: bool = False, stop: bool = False, board: str = "uno"
                  ) -> dict[str, Any]:
    """Run a rest-to-rest move of every joint through the model's firmware for ``board``
    (an ATmega328P board: ``uno`` or ``nano``) on simavr.

    ``worst_cycles``: simavr's span of the Timer1 vector, first instruction to
    ``reti``, over every tick of the run (boot, hold, the move, hold again);
    ``chip_worst_cycles``: the firmware's own Timer1 stamp (from the compare match,
    so interrupt latency included, in prescaler units). Flash and RAM are of the
    firmware with the test hook. ``stages`` adds a second run of a build with
    ``RT_PROFILE`` markers: worst and mean cycles of each stage of the tick
    (safety, setpoints = piece evaluation, control_step, outputs). ``stop`` adds a
    third run that STOPs the move halfway, every joint at full speed:
    ``stop_worst_cycles`` is its worst tick (the tick that takes the stop and begins
    the deceleration, and the decelerating ticks after it).
    """
    rate_hz = model.control.rate_hz
    delta = []
    for i, j in enumerate(model.joints):
        room = j.limits.q_max if i % 2 == 0 else -j.limits.q_min
        delta.append((1 if i % 2 == 0 else -1) * max(0.0, min(0.5, 0.5 * room)))
    move = poly_move(model, delta, duration, degree)
    total = sum(p.ticks for p in move)
    ticks = total + 40
    model = without_arm(model)  # the rig runs it with no arm at the pins
    fw = build_probe(model, ticks, move, board=board)
    spans, tick_report, rec = run_probe_on_rig(fw, model.n, ticks / rate_hz + 1.0)
    span = spans.get(SPAN_TICK)
    if span is None:
        raise SimavrError("the control tick never ran")
    tick_cycles = round(F_CPU / rate_hz)
    st = rec.status
    out = {
        "target": "simavr atmega328p @ 16 MHz",
        "joints": model.n,
        "rate_hz": rate_hz,
        "piece_degree": max(p.degree for p in move),
        "pieces": len(move),
        "ticks": span.count,
        "worst_cycles": span.max,
        "mean_cycles": round(span.mean, 1),
        "min_cycles": span.min,
        "last_cycles": st.cycles_last,
        "chip_worst_cycles": st.cycles_worst,
        "cycles_per_joint": round(span.max / model.n, 1),
        "tick_cycles": tick_cycles,
        "cpu_share": round(span.max / tick_cycles, 4),
        "start_jitter_pp_cycles": tick_report.get("jitter_pp"),
        "latency_max_cycles": tick_report.get("latency_max"),
        "overruns": st.overruns,
        "final_state": st.state,
        "start_result": rec.start_result,
        "flash_bytes": fw.flash,
        "ram_bytes": fw.ram,
        "flash_budget": fw.flash_budget,
        "ram_budget": fw.ram_budget,
        "queue_depth": fw.queue_depth,
    }
    if stop:
        # the probe starts the move at tick 1 or 2: halfway is well inside it
        sfw = build_probe(model, ticks, move, board=board,
                          defines={"PROBE_STOP_AT": total // 2})
        sspans, _, srec = run_probe_on_rig(sfw, model.n, ticks / rate_hz + 1.0)
        out["stop_worst_cycles"] = sspans[SPAN_TICK].max
        out["stop_cpu_share"] = round(sspans[SPAN_TICK].max / tick_cycles, 4)
        out["stop_final_state"] = srec.status.state
        out["stop_overruns"] = srec.status.overruns
    if stages:
        pfw = build_probe(model, ticks, move, board=board, defines={"RT_PROFILE": 1})
        pspans, _, _ = run_probe_on_rig(pfw, model.n, ticks / rate_hz + 1.0)
        out["stages"] = {name: {"worst": pspans[i].max, "mean": round(pspans[i].mean, 1)}
                         for i, name in STAGES.items() if i in pspans}
    return out


if __name__ == "__main__":  # python -m armloop.hil.runtime_sim

    print(json.dumps([measure_isr(n) for n in (1, 2, 4, 5)], indent=2))
