"""Rendering: deterministic, atomic, self-describing, compiles clean for host and AVR."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import jinja2
import pytest

from armloop.codegen import render as rd
from armloop.codegen.toolchain import ATMEGA328P_FLASH, FIRMWARE_SRC
from armloop.host.app.cli import main
from armloop.host.model.arm import load_model
from armloop.host.model.errors import ArmloopError
from tests.support import SEED_ARM, build_model
from tests.support import SIX_ARM as SIX

WARN = ["-Wall", "-Wextra", "-Werror", "-std=c11"]


def test_same_model_same_bytes(seed_model, tmp_path):
    a = rd.render(seed_model)
    b = rd.render(load_model(SEED_ARM))
    assert a == b
    rd.write_generated(a, tmp_path / "x")
    rd.write_generated(b, tmp_path / "y")
    for name in a:
        assert (tmp_path / "x" / name).read_bytes() == (tmp_path / "y" / name).read_bytes()
    # a model loaded from another path is the same model
    other = tmp_path / "copy.toml"
    shutil.copy(SEED_ARM, other)
    assert rd.render(load_model(other)) == a


def test_files_say_generated_from_what_and_no_timestamp(seed_model):
    files = rd.render(seed_model)
    h = seed_model.model_hash()
    for name in (*rd.GENERATED_SOURCES, rd.REPORT):
        text = files[name]
        assert h in text and "seed-arm" in text
        assert "GENERATED" in text or "Generated" in text
        assert not re.search(r"\b20\d\d-\d\d-\d\d\b|\d\d:\d\d:\d\d", text)
    assert '#define ARMLOOP_MODEL_HASH "' + h + '"' in files["armloop_model.h"]
    hash8 = ", ".join(f"0x{b:02x}" for b in bytes.fromhex(h)[:8])
    assert f"#define ARMLOOP_MODEL_HASH8 {{ {hash8} }}" in files["armloop_model.h"]


def test_different_models_differ(seed_model):
    changed = build_model(lambda d: d["joint"][0]["gains"].update(kp=21.0))
    a, b = rd.render(seed_model), rd.render(changed)
    assert a["armloop_control.c"] != b["armloop_control.c"]
    assert a["armloop_model.h"] != b["armloop_model.h"]


def test_strict_undefined():
    env = rd._env()
    with pytest.raises(jinja2.UndefinedError):
        env.from_string("{{ nothing_here }}").render({})


def test_unrepresentable_model_writes_nothing(tmp_path, capsys):
    bad = build_model(lambda d: d["control"].update(rate_hz=300.0))
    out = tmp_path / "gen"
    with pytest.raises(ArmloopError, match="300"):
        rd.generate(bad, out)
    assert not out.exists() or list(out.iterdir()) == []
    toml = tmp_path / "bad.toml"
    toml.write_text(SEED_ARM.read_text().replace("rate_hz = 200.0", "rate_hz = 300.0"))
    assert main(["generate", str(toml), "--out", str(out)]) == 2
    assert "rate_hz = 300" in capsys.readouterr().err
    assert not out.exists() or list(out.iterdir()) == []


def test_write_failure_leaves_old_files_and_no_temporaries(tmp_path, monkeypatch):
    out = tmp_path / "gen"
    rd.generate(load_model(SEED_ARM), out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    files = rd.render(load_model(SIX))
    calls = []
    real = rd.os.fdopen

    def failing(fd, *a, **k):
        calls.append(fd)
        if len(calls) == 3:
            rd.os.close(fd)
            raise OSError(28, "No space left on device")
        return real(fd, *a, **k)

    monkeypatch.setattr(rd.os, "fdopen", failing)
    with pytest.raises(ArmloopError, match="No space left"):
        rd.write_generated(files, out)
    after = {p.name: p.read_bytes() for p in out.iterdir()}
    assert after == before  # nothing replaced, no temporary left behind


def test_generate_command(tmp_path, capsys):
    out = tmp_path / "g"
    assert main(["generate", str(SIX), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted([*rd.GENERATED_SOURCES, rd.REPORT, "trig_table.inc"])
    assert "six-joint-arm" in capsys.readouterr().out
    report = (out / rd.REPORT).read_text()
    assert "Q17" in report and "Error budgets" in report


def _compile(cc: str, flags: list[str], gen: Path, src: str, out: Path) -> None:
    proc = subprocess.run([cc, *flags, *WARN, f"-I{gen}", f"-I{FIRMWARE_SRC}", "-c",
                          str(gen / src), "-o", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.native
@pytest.mark.avr
@pytest.mark.parametrize("arm", [SEED_ARM, SIX], ids=["seed", "six"])
def test_generated_c_compiles_host_and_avr(arm, tmp_path):
    gen = tmp_path / "gen"
    rd.generate(load_model(arm), gen)
    for src in ("armloop_control.c", "armloop_control_float.c"):
        _compile("gcc", ["-O2"], gen, src, tmp_path / "h.o")
    _compile("avr-gcc", ["-mmcu=atmega328p", "-Os"], gen, "armloop_control.c", tmp_path / "a.o")
    _compile("avr-gcc", ["-mmcu=atmega328p", "-Os"], gen, "armloop_control_float.c",
             tmp_path / "f.o")
    size = subprocess.run(["avr-size", "-A", str(tmp_path / "a.o")], capture_output=True,
                          text=True, check=True).stdout
    text = sum(int(m.group(1)) for m in re.finditer(r"^\.text\S*\s+(\d+)", size, re.M))
    assert 0 < text < ATMEGA328P_FLASH // 2  # leaves the Uno room for the runtime


@pytest.mark.simavr
def test_control_step_on_simavr_bit_exact_and_within_the_cycle_estimate():
    """Tier 4 for the control step: the real AVR code on the emulated chip, 0 mismatches,
    and its worst cycles within the estimate quantize() uses to refuse rates."""
    from armloop.codegen.quantize import STEP_CYCLES_BASE, STEP_CYCLES_PER_JOINT
    from armloop.host.app.bench_avr import measure_control_step

    for n in (1, 6):
        r = measure_control_step(n)
        assert r["vectors"] == 48 and r["mismatches_vs_integer_reference"] == 0
        # the inlined table cosine and every gravity stage, on 1,000 poses on the chip
        assert r["gravity_poses"] == 1000 and r["gravity_mismatches_vs_integer_reference"] == 0
        assert r["fixed_step_cycles_max"] <= STEP_CYCLES_BASE + STEP_CYCLES_PER_JOINT * n
        assert r["float_to_fixed_ratio"] > 2  # what the fixed-point design buys


@pytest.mark.simavr
def test_bench_whole_tick_figures():
    """``armloop bench``'s whole-tick figures: the move and the move stopped halfway."""
    from armloop.host.app.bench_avr import measure_whole_tick

    r = measure_whole_tick(1)
    assert r["isr_overruns"] == 0 and r["isr_stop_overruns"] == 0
    assert 0 < r["isr_worst_cycles"] == r["isr_cycles_per_joint"] < 16_000
    assert 0 < r["isr_stop_worst_cycles"] < 16_000
    assert r["isr_share_of_1khz_tick"] == round(r["isr_worst_cycles"] / 16_000, 4)
