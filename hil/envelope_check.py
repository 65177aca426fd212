"""The board's envelope check against its integer reference, natively and on the AVR.

:func:`envelope_cases` makes slots from a model: planned moves (trapezoid, S-curve and
quintic, streamed whole) and adversarial pieces (random degrees and differences around
and beyond the envelope's bounds, poses at and past the limits, jumps, differences past
their widths). :func:`run_native` (an ASan/UBSan build for the host) and :func:`run_avr`
(avr-gcc, the ELF on simavr) run ``firmware/test/envelope_probe.c`` over them;
:func:`reference_answers` is what :mod:`armloop.codegen.envelope` says. The bar: every
answer equal (status, refused joint and state).
"""

from __future__ import annotations

import math
import struct
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from armloop.codegen import toolchain as tc
from armloop.codegen.envelope import OK, Envelope, check_joint
from armloop.codegen.firmware_build import generated_files, load_board, wired_board
from armloop.codegen.pieces_fixed import FD_FRAC_BITS, MAX_DEGREE, FixedPiece
from armloop.hil.cycles import SimavrError, run_elf
from armloop.host.link.streamer import fixed_pieces
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.sync import plan_for_model

#: Bytes of flash the Uno build may give its table of cases.
_AVR_TABLE_BYTES = 20000


@dataclass(frozen=True)
class Case:
    """One slot: every joint's ``[D0..Dd]`` (int64), its ticks, and whether it continues."""

    ticks: int
    degree: int
    diffs: tuple[tuple[int, ...], ...]
    continues: bool


def reference_answers(model: ArmModel, cases: Sequence[Case]) -> list[tuple[int, int, int]]:
    """``(status, joint, state)`` per case from the integer reference, the accepted slots'
    ends carried to the next case as ``envelope_probe.c`` does (zero before any)."""
    env = Envelope.of(model)
    ends = [(0, 0)] * model.n
    out = []
    for c in cases:
        new, answer = [], (OK, 0, 0)
        for j, d in enumerate(c.diffs):
            status, tick, end = check_joint(env, j, list(d), c.ticks,
                                            ends[j] if c.continues else None)
            if status != OK:
                answer = (status, j, tick)
                break
            new.append(end)
        if answer[0] == OK:
            ends = new
        out.append(answer)
    return out


def _wrap64(x: int) -> int:
    return ((int(x) + (1 << 63)) & ((1 << 64) - 1)) - (1 << 63)


def _case(p: FixedPiece, continues: bool) -> Case:
    diffs = tuple(tuple(_wrap64(v) for v in (list(d) + [0] * 6)[:p.degree + 1])
                  for d in p.diffs)
    return Case(p.ticks, p.degree, diffs, continues)


def envelope_cases(model: ArmModel, randoms: int = 200, seed: int = 11) -> list[Case]:
    """Planned moves (accepted) and ``randoms`` adversarial slots for ``model``."""
    rng = np.random.default_rng(seed)
    env = Envelope.of(model)
    rate = model.control.rate_hz
    lo = np.array([j.limits.q_min for j in model.joints])
    hi = np.array([j.limits.q_max for j in model.joints])
    cases: list[Case] = []
    for profile, (q0, q1) in zip(("trapezoid", "scurve", "quintic"),
                                 ((lo, hi), (hi, rng.uniform(lo, hi)),
                                  (rng.uniform(lo, hi), lo)), strict=True):
        pieces = fixed_pieces(model, plan_for_model(model, q0, q1, profile).to_pieces())
        cases += [_case(p, k > 0) for k, p in enumerate(pieces)]
    for _ in range(randoms):
        degree = int(rng.integers(0, MAX_DEGREE + 1))
        ticks = int(rng.choice([1, 2, 3, int(rng.integers(1, 60)), int(rng.integers(60, 300))]))
        diffs = []
        for j, e in enumerate(env.joints):
            cpr = model.joints[j].encoder.counts / (2 * math.pi) * 2**FD_FRAC_BITS
            where = rng.choice(["inside", "near_lo", "near_hi", "beyond", "any"])
            span = hi[j] - lo[j]
            q = {"inside": rng.uniform(lo[j], hi[j]),
                 "near_lo": lo[j] + rng.uniform(-0.02, 0.1) * span,
                 "near_hi": hi[j] - rng.uniform(-0.02, 0.1) * span,
                 "beyond": rng.choice([lo[j], hi[j]]) + rng.uniform(-0.5, 0.5),
                 "any": rng.uniform(-10, 10)}[where]
            d = [round(q * cpr)]
            v_b = e.v_lim * 2**env.speed_shift
            a_b = e.a_lim * 2**env.accel_shift
            scale = float(rng.choice([0.0, 0.3, 0.9, 1.0, 1.01, 2.0, 40.0]))
            for k in range(1, degree + 1):
                mag = v_b if k == 1 else a_b / (rate / 20) ** (k - 2)
                d.append(round(rng.uniform(-1, 1) * scale * mag))
            if rng.random() < 0.05 and degree >= 1:  # exactly at a bound
                d[1] = int(rng.choice([v_b - 1, v_b, -v_b, -v_b - 1]))
            if rng.random() < 0.05 and degree >= 3:  # past its width
                d[3] = int(rng.choice([1, -1])) << (8 * env.widths[2] - 1)
            diffs.append(tuple(_wrap64(x) for x in d))
        cases.append(Case(ticks, degree, tuple(diffs), bool(rng.random() < 0.5)))
    return cases


def _render(model: ArmModel, cases: Sequence[Case]) -> str:
    rows = []
    for c in cases:
        joints = ", ".join("{ " + ", ".join(f"{v}LL" if v != -(1 << 63) else "INT64_MIN"
                                            for v in (list(d) + [0] * 6)[:6]) + " }"
                           for d in c.diffs)
        rows.append(f"    {{ {c.ticks}u, {c.degree}u, {int(c.continues)}u, {{ {joints} }} }},")
    return "static const env_case_t env_cases[] BOARD_ROM = {\n" + "\n".join(rows) + "\n};\n"


def _files(model: ArmModel, cases: Sequence[Case]) -> dict[str, str]:
    files = generated_files(model, load_board(wired_board(model)))
    files["envelope_cases.inc"] = _render(model, cases)
    return files


_SOURCES = [tc.FIRMWARE_SRC / "runtime" / "envelope.c", tc.FIRMWARE_SRC / "pieces.c",
            tc.FIRMWARE_TEST / "envelope_probe.c"]
_INCLUDES = [tc.FIRMWARE_SRC, tc.FIRMWARE_SRC / "runtime", tc.FIRMWARE_TEST]


def _parse(out: bytes, n: int) -> list[tuple[int, int, int]]:
    if len(out) != 4 * n + 1 or out[-1:] != b"E":
        raise ArmloopError(f"envelope probe output malformed ({len(out)} bytes for {n} cases)")
    return [struct.unpack_from("<BBH", out, 4 * i) for i in range(n)]


def _build(model: ArmModel, cases: Sequence[Case], avr: bool) -> Path:
    """``envelope_probe`` over ``cases`` (cached): for the ATmega328P, or for the host
    with ASan/UBSan; the program's path."""
    if avr:
        gcc, flags, name = tc.require("avr-gcc", "install gcc-avr and avr-libc"), tc.AVR_FLAGS, \
            "envelope-avr"
    else:
        gcc, flags, name = tc.require("gcc", "install the host C compiler"), tc.SANITIZE_FLAGS, \
            "envelope-native"
    exe = "envelope_probe.elf" if avr else "envelope_probe"
    files = _files(model, cases)
    key = tc.cache_key([name, tc.tool_identity(gcc), *flags],
                       _SOURCES + tc.firmware_headers(), list(files.values()))

    def build(tmp):
        gen = tc.write_generated(tmp, files)
        tc.run([gcc, *flags, *(f"-I{p}" for p in _INCLUDES), f"-I{gen}",
                *map(str, _SOURCES), "-o", str(tmp / exe)])

    out, _ = tc.cached_build(name, key, build)
    return out / exe


def run_native(model: ArmModel, cases: Sequence[Case]) -> list[tuple[int, int, int]]:
    """The check built for the host with ASan/UBSan over ``cases``."""
    proc = subprocess.run([str(_build(model, cases, avr=False))], capture_output=True,
                          timeout=300)
    if proc.returncode != 0:
        raise ArmloopError(f"native envelope probe failed: {proc.stderr.decode()[-2000:]}")
    return _parse(proc.stdout, len(cases))


def _avr_batch(n_joints: int) -> int:
    """Cases per Uno build: as many as its flash holds."""
    return max(1, _AVR_TABLE_BYTES // (4 + 48 * n_joints))


def run_avr(model: ArmModel, cases: Sequence[Case]) -> list[tuple[int, int, int]]:
    """The check built with avr-gcc for the ATmega328P, run on simavr, over ``cases`` (in
    batches that fit the flash)."""
    per = _avr_batch(model.n)
    answers: list[tuple[int, int, int]] = []
    for k in range(0, len(cases), per):
        answers += _run_avr_batch(model, cases[k:k + per])[0]
    return answers


def avr_check_cycles(model: ArmModel) -> dict:
    """Cycles of the load-time check on the ATmega328P: the planned moves of
    :func:`envelope_cases` (every piece accepted, every state stepped) in one run; the
    whole run over the joint-states checked (the probe's own copying and output included,
    so an upper bound per state)."""
    cases = envelope_cases(model, randoms=0)[:_avr_batch(model.n)]
    _, run = _run_avr_batch(model, cases)
    states = sum((c.ticks + 1) * model.n for c in cases)
    return {"joint_states": states, "cycles": run.cycles,
            "cycles_per_joint_state": round(run.cycles / states, 1)}


def _run_avr_batch(model: ArmModel, cases: Sequence[Case]):
    """(answers, the simavr run) of one Uno build over ``cases``."""
    run = run_elf(_build(model, cases, avr=True))
    if run.status != "done" or run.exit_code != 0:
        raise SimavrError(f"envelope probe did not finish on simavr: {run.status}")
    return _parse(run.uart, len(cases)), run


__all__ = ["Case", "avr_check_cycles", "envelope_cases", "reference_answers", "run_avr",
           "run_native"]
