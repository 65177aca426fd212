"""Benchmarks printed by ``armloop bench``: measured here, never guessed.

Each section is a function returning a dict of figures; sections register with
:func:`section`. Host timings are the median of repeated runs (these machines are
shared and noisy: compare figures as ratios measured in one run, not across runs).
"""

from __future__ import annotations

import importlib
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from armloop.codegen.firmware_build import build_firmware
from armloop.hil.cosim import cosimulate
from armloop.hil.cycles import measure
from armloop.hil.simavr_rig import F_CPU, run_elf
from armloop.host.app.bench_link import link_bench
from armloop.host.link.messages import link_budget
from armloop.host.model.arm import load_model
from armloop.host.model.resources import example, examples_dir
from armloop.host.model.trajectory.sync import plan_joint_move

Section = Callable[[bool], dict[str, Any]]
_SECTIONS: dict[str, tuple[str, Section]] = {}


def section(name: str, title: str) -> Callable[[Section], Section]:
    """Register a benchmark section; the function takes ``quick`` and returns figures."""

    def register(fn: Section) -> Section:
        _SECTIONS[name] = (title, fn)
        return fn

    return register


def sections() -> dict[str, tuple[str, Section]]:
    _load_builtin()
    return dict(_SECTIONS)


def _load_builtin() -> None:

    for mod in ("armloop.host.app.bench", "armloop.host.app.bench_avr"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise


def median_time(fn: Callable[[], Any], repeat: int, number: int = 1) -> float:
    """Median wall time of ``number`` calls of ``fn`` over ``repeat`` rounds, per call (s)."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        times.append((time.perf_counter() - t0) / number)
    return statistics.median(times)


@section("planning", "trajectory planning and sampling (host)")
def bench_planning(quick: bool) -> dict[str, Any]:

    rng = np.random.default_rng(1)
    q0 = rng.uniform(-1.0, 1.0, 6)
    q1 = rng.uniform(-1.0, 1.0, 6)
    v, a, j = np.full(6, 1.0), np.full(6, 2.0), np.full(6, 10.0)
    repeat = 5 if quick else 15
    plan_s = median_time(lambda: plan_joint_move(q0, q1, v, a, j, profile="scurve"), repeat, 20)
    jt = plan_joint_move(q0, q1, v, a, j, profile="scurve")
    pp_s = median_time(jt.to_pieces, repeat, 5)
    pp = jt.to_pieces()
    n = 10**5 if quick else 10**6
    t = np.linspace(0.0, pp.duration, n)
    sample_s = median_time(lambda: pp.sample(t), 3)
    return {
        "scurve_6joint_plan_us": plan_s * 1e6,
        "scurve_6joint_to_pieces_us": pp_s * 1e6,
        "pieces": len(pp.pieces),
        "samples": n,
        "sample_ns_per_sample": sample_s / n * 1e9,
    }


@section("avr_kernels", "fixed-point kernels on the emulated ATmega328P (simavr)")
def bench_avr_kernels(quick: bool) -> dict[str, Any]:
    """Cycle counts of piece evaluation and the sine lookup, measured on simavr."""

    m = measure()
    out: dict[str, Any] = {"target": m["target"]}
    for name, span in m["cycles"].items():
        out[f"{name}_cycles"] = span["max"]
    out["bench_flash_bytes"] = m["flash_bytes"]
    out["bench_ram_bytes"] = m["ram_bytes"]
    out["mismatches_vs_integer_reference"] = sum(m["mismatches"].values())
    return out


@section("link", "serial link: wire bytes per second of motion at 250000 baud")
def bench_link(quick: bool) -> dict[str, Any]:
    """Link utilisation per direction for real planned moves, and host encode cost."""

    budget = link_budget()
    out: dict[str, Any] = {}
    for case in budget["cases"]:
        name = case["name"]
        out[name] = {
            "to_board_bytes_per_s": round(case["host_to_board_bytes_per_s"], 1),
            "to_board_utilisation": round(case["host_to_board_utilisation"], 4),
            "to_host_bytes_per_s": round(case["board_to_host_bytes_per_s"], 1),
            "to_host_utilisation": round(case["board_to_host_utilisation"], 4),
            "pieces": case["pieces"],
        }
    for key, value in budget.items():
        if key != "cases" and not isinstance(value, (list, dict)):
            out[key] = value
    return out


@section("link_host", "serial link: host cost per piece and round trip to the native board")
def bench_link_host(quick: bool) -> dict[str, Any]:
    """Quantize/frame/session cost per piece (µs) and the pty round trip (ms)."""

    return link_bench(quick)


@section("firmware", "the product firmware's flash and RAM per example arm")
def bench_firmware(quick: bool) -> dict[str, Any]:
    """Flash and static RAM of ``armloop build`` for each example arm on its board."""


    examples = examples_dir()
    out: dict[str, Any] = {}
    for toml, board in (("seed_arm.toml", "uno"), ("six_joint_arm.toml", "mega")):
        fw = build_firmware(load_model(examples / toml), board)
        out[f"{toml} on {board}"] = {
            "flash_bytes": fw.flash, "flash_budget": fw.flash_budget,
            "ram_bytes": fw.ram, "ram_budget": fw.ram_budget, "queue_slots": fw.queue_depth,
        }
    return out


@section("rig", "the product firmware on the simavr rig: tick cycles, jitter, emulation speed")
def bench_rig(quick: bool) -> dict[str, Any]:
    """The seed arm's firmware run free on the rig for a few emulated seconds (holding its
    boot pose): worst and mean tick cycles, start jitter, and emulated s per wall s;
    then the same with the plant co-simulated at the pins (lockstep)."""


    model = load_model(example("seed_arm"))
    fw = build_firmware(model, "uno")
    seconds = 2.0 if quick else 10.0
    t0 = time.perf_counter()
    report = run_elf(fw.elf, timeout=600.0, max_cycles=int(seconds * F_CPU))
    wall = time.perf_counter() - t0
    tick = report.tick or {}
    out: dict[str, Any] = {
        "model": model.name,
        "rate_hz": model.control.rate_hz,
        "emulated_s": round(report.seconds, 3),
        "tick_period_cycles": tick.get("period"),
        "tick_worst_cycles": tick.get("worst_cycles"),
        "tick_mean_cycles": tick.get("mean_cycles"),
        "tick_share_of_period": tick.get("budget_share"),
        "tick_start_jitter_pp_cycles": tick.get("jitter_pp"),
        "free_running_speed": round(report.seconds / wall, 2),
    }

    ticks = int((1.0 if quick else 4.0) * model.control.rate_hz)
    t0 = time.perf_counter()
    co = cosimulate(model, fw.elf, ticks)
    wall = time.perf_counter() - t0
    out["lockstep_emulated_s"] = round(ticks / model.control.rate_hz, 3)
    out["lockstep_speed"] = round(ticks / model.control.rate_hz / wall, 2)
    out["lockstep_hold_error_counts"] = int(abs(co.tick_counts[-1]).max())
    return out
