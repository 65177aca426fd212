"""The AVR build (-Werror) and the emulated ATmega328P: same integers, cycles within budget."""

from __future__ import annotations

import pytest

from armloop.codegen import toolchain as build
from armloop.hil import cycles


@pytest.fixture(scope="module")
def bench():
    return cycles.measure()


@pytest.mark.avr
def test_avr_build_fits_the_board():
    b = build.build_avr()
    assert b.elf.exists() and b.hex.exists()
    assert b.hex.read_text().startswith(":")
    assert 0 < b.flash < build.ATMEGA328P_FLASH
    assert 0 < b.ram < build.ATMEGA328P_RAM // 2


@pytest.mark.avr
def test_second_build_is_cached():
    build.build_avr()
    assert build.build_avr().cached


@pytest.mark.avr
def test_build_error_is_reported(tmp_path, monkeypatch):
    monkeypatch.setenv("ARMLOOP_BUILD_DIR", str(tmp_path))
    with pytest.raises(build.BuildError, match="avr-gcc"):
        build.build_avr(name="bad", flags=("-DBENCH_FD_VECTORS=\"x\"",))


@pytest.mark.simavr
def test_simavr_computes_the_reference_integers(bench):
    assert bench["vectors"] == {"fd": 240 + 6, "horner": 240, "trig": 400}  # + 6 chained joints
    assert bench["mismatches"] == {"fd": 0, "horner": 0, "trig": 0}
    assert bench["unmatched_markers"] == 0


@pytest.mark.simavr
def test_cycle_counts_are_within_budget(bench):
    c = bench["cycles"]
    assert c["marker_overhead"]["max"] <= 2
    for name in ("fd_step_degree3", "fd_step_degree5", "horner_step_degree3", "sin_q15"):
        assert c[name]["count"] > 0
        assert 0 < c[name]["min"] <= c[name]["max"]
    # The chosen algorithm: forward differences, < 1000 cycles per joint with margin.
    assert c["fd_step_degree5"]["max"] < 0.75 * cycles.CYCLE_BUDGET_PER_JOINT
    assert c["fd_step_degree3"]["max"] < c["fd_step_degree5"]["max"]
    # Horner pays a wide multiply per degree: it is the slower of the two at degree 5.
    assert c["horner_step_degree5"]["max"] > c["fd_step_degree5"]["max"]
    assert c["sin_q15"]["max"] < 200
    # The runtime's chained pass over six joints beats six separate calls.
    assert c["fd_step_n_degree5_6_joints"]["max"] < c["fd_step_degree5_6_joints"]["max"]
    # Six joints of degree-5 pieces at 1 kHz take well under 40 % of the CPU.
    assert bench["budget"]["fd_degree5_6_joints_cpu_share"] < 0.5 * cycles.CPU_SHARE_BUDGET


@pytest.mark.simavr
def test_a_hang_is_a_timeout():
    run = cycles.run_elf(build.build_avr().elf, max_cycles=100_000)
    assert run.status == "timeout"


def test_malformed_bench_output_is_an_error():
    with pytest.raises(cycles.SimavrError):
        cycles.parse_bench(b"F\x05")
    with pytest.raises(cycles.SimavrError, match="end record"):
        cycles.parse_bench(b"")
