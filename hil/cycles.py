"""Cycle counts and bit-exactness on the emulated ATmega328P (simavr, 16 MHz).

:func:`run_elf` runs any AVR ELF on the HIL rig (``hil/rig``, ELF mode) and
returns the marker spans (GPIOR0 opens span id, GPIOR1 closes it) and the UART0
bytes. :func:`measure` builds ``firmware/test/avr_bench.c``, runs it, checks every
vector the chip reports against the Python integer reference and returns a dict of
cycle counts and mismatch counts (``armloop bench`` prints it).
"""

from __future__ import annotations

import json
import struct
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from armloop.codegen.pieces_fixed import fd_step, horner_eval
from armloop.codegen.toolchain import (
    ATMEGA328P_FLASH,
    ATMEGA328P_RAM,
    build_avr,
)
from armloop.codegen.trig import cos_q15, sin_q15
from armloop.hil.simavr_rig import run_elf as rig_run_elf

F_CPU = 16_000_000
DEFAULT_MAX_CYCLES = 400_000_000  # 25 s of emulated time: far beyond any bench run
BENCH_STEPS = 6  # firmware/test/avr_bench.c
CYCLE_BUDGET_PER_JOINT = 1000
TICK_RATE_HZ = 1000
CPU_SHARE_BUDGET = 0.40

SPAN_NAMES = {
    0: "marker_overhead",
    1: "fd_step_degree3",
    2: "fd_step_degree5",
    3: "fd_step_other_degree",
    4: "horner_step_degree3",
    5: "horner_step_degree5",
    6: "horner_step_other_degree",
    7: "sin_q15",
    8: "fd_step_degree5_6_joints",
    9: "horner_step_degree5_6_joints",
    10: "fd_step_n_degree5_6_joints",
}


class SimavrError(RuntimeError):
    """The emulated program did not finish cleanly (hang, crash, bad output)."""


@dataclass(frozen=True)
class Span:
    count: int
    min: int
    max: int
    total: int

    @property
    def mean(self) -> float:
        return self.total / self.count


@dataclass(frozen=True)
class SimavrRun:
    status: str  # "done", "timeout", "halted" or "crashed"
    exit_code: int
    cycles: int
    unmatched: int
    spans: dict[int, Span]
    uart: bytes


#: The rig's end states as this module has always named them.
_RIG_STATUS = {"done": "done", "ok": "timeout", "crash": "crashed", "halted": "halted",
               "hang": "timeout", "watchdog": "crashed"}


def run_elf(elf: Path, max_cycles: int = DEFAULT_MAX_CYCLES) -> SimavrRun:
    """Run ``elf`` on the HIL rig's emulated ATmega328P (``hil/rig``) until it writes
    GPIOR2 (status "done", exit code the value written) or hits ``max_cycles``
    ("timeout"); a crash is "crashed", a sleep with interrupts off "halted"."""

    with tempfile.TemporaryDirectory(prefix="armloop-simavr-") as tmp:
        log = Path(tmp) / "uart.bin"
        rep = rig_run_elf(elf, timeout=600.0, max_cycles=max_cycles, uart_log=log)
        uart = log.read_bytes() if log.exists() else b""
    return SimavrRun(_RIG_STATUS.get(rep.status, rep.status),
                     int(rep.raw.get("exit_code", -1)), rep.cycles,
                     int(rep.raw.get("unmatched", 0)), rig_spans(rep.spans), uart)


def rig_spans(spans: dict[int, dict[str, Any]]) -> dict[int, Span]:
    """The rig report's marker spans (count, min, max and exact sum of each id)."""
    return {i: Span(int(v["count"]), int(v["min"]), int(v["max"]), int(v["sum"]))
            for i, v in spans.items()}


# ----------------------------------------------------------------------------- bench records


@dataclass(frozen=True)
class BenchRecords:
    fd: list[tuple[int, tuple[int, ...], tuple[int, ...], tuple[int, ...]]]
    horner: list[tuple[int, int, int, tuple[int, ...], tuple[int, ...]]]
    trig: list[tuple[int, int, int]]


def parse_bench(uart: bytes) -> BenchRecords:
    """Decode the bench's UART records; raises :class:`SimavrError` on a malformed stream."""
    try:
        return _parse_bench(uart)
    except (struct.error, IndexError) as e:
        raise SimavrError(f"truncated bench output ({len(uart)} bytes): {e}") from None


def _parse_bench(uart: bytes) -> BenchRecords:
    fd, horner, trig = [], [], []
    pos = 0
    while True:
        if pos >= len(uart):
            raise SimavrError("bench output ended without its end record")
        tag = uart[pos:pos + 1]
        pos += 1
        if tag == b"F":
            degree = uart[pos]
            diffs = struct.unpack_from("<6q", uart, pos + 1)
            outs = struct.unpack_from(f"<{BENCH_STEPS}i", uart, pos + 49)
            final = struct.unpack_from("<6q", uart, pos + 49 + 4 * BENCH_STEPS)
            pos += 49 + 4 * BENCH_STEPS + 48
            fd.append((degree, diffs, outs, final))
        elif tag == b"H":
            degree, shift = uart[pos], uart[pos + 1]
            (u0,) = struct.unpack_from("<H", uart, pos + 2)
            coeffs = struct.unpack_from("<6i", uart, pos + 4)
            outs = struct.unpack_from(f"<{BENCH_STEPS}i", uart, pos + 28)
            pos += 28 + 4 * BENCH_STEPS
            horner.append((degree, shift, u0, coeffs, outs))
        elif tag == b"T":
            trig.append(struct.unpack_from("<Hhh", uart, pos))
            pos += 6
        elif tag == b"E":
            return BenchRecords(fd, horner, trig)
        else:
            raise SimavrError(f"unexpected byte {tag!r} at offset {pos - 1} of the bench output")


def check_bench(rec: BenchRecords) -> dict[str, int]:
    """Mismatches between the chip's results and the integer reference, per kind."""
    bad_fd = 0
    for degree, diffs, outs, final in rec.fd:
        state = list(diffs[: degree + 1])
        ref = [fd_step(state) for _ in range(BENCH_STEPS)]
        ref_final = tuple(state) + (0,) * (len(diffs) - degree - 1)  # load zeroes the rest
        bad_fd += (tuple(ref) != outs) + (ref_final != final)
    bad_h = 0
    for degree, shift, u0, coeffs, outs in rec.horner:
        du = 1 << (16 - shift)
        ref = tuple(horner_eval(coeffs[: degree + 1], (u0 + s * du) & 0xFFFF)
                    for s in range(BENCH_STEPS))
        bad_h += ref != outs
    bad_t = sum((sin_q15(a), cos_q15(a)) != (s, c) for a, s, c in rec.trig)
    return {"fd": bad_fd, "horner": bad_h, "trig": bad_t}


def measure(max_cycles: int = DEFAULT_MAX_CYCLES) -> dict[str, Any]:
    """Build and run the bench on simavr; cycle counts, sizes and mismatch counts as a dict.

    Cycle figures are per call, including call/return and argument set-up; the
    marker pair itself costs ``cycles.marker_overhead`` (subtract it for the net).
    """
    build = build_avr()
    run = run_elf(build.elf, max_cycles)
    if run.status != "done" or run.exit_code != 0:
        raise SimavrError(f"bench did not finish: {run.status} after {run.cycles} cycles")
    rec = parse_bench(run.uart)
    mismatches = check_bench(rec)
    cycles = {SPAN_NAMES.get(i, f"span{i}"): {"count": s.count, "min": s.min, "max": s.max,
                                              "mean": round(s.mean, 1)}
              for i, s in sorted(run.spans.items())}
    tick = F_CPU // TICK_RATE_HZ
    six = run.spans.get(10) or run.spans.get(8)
    return {
        "target": "simavr atmega328p @ 16 MHz",
        "elf": str(build.elf),
        "flash_bytes": build.flash,
        "ram_bytes": build.ram,
        "flash_budget": ATMEGA328P_FLASH,
        "ram_budget": ATMEGA328P_RAM,
        "emulated_cycles": run.cycles,
        "unmatched_markers": run.unmatched,
        "cycles": cycles,
        "vectors": {"fd": len(rec.fd), "horner": len(rec.horner), "trig": len(rec.trig)},
        "mismatches": mismatches,
        "budget": {
            "cycles_per_joint": CYCLE_BUDGET_PER_JOINT,
            "tick_cycles_at_1khz": tick,
            "fd_degree5_6_joints_cpu_share": round(six.max / tick, 4) if six else None,
        },
    }


if __name__ == "__main__":  # python -m armloop.hil.cycles

    print(json.dumps(measure(), indent=2))
