"""``armloop bench`` section "avr": the generated control step on the emulated ATmega328P.

For 1, 2, 4 and 6 joints (the first joints of ``examples/six_joint_arm.toml``) the
control step is generated, compiled for the ATmega328P with a bench program holding
vectors in flash (``templates/avr_control_bench.c.j2``) and run on simavr
(``armloop.hil.cycles.run_elf``). Reported per joint count: worst and mean cycles of the
integer step, of the float version of the same algorithm and of the gravity term,
their ratio, flash and RAM of the step's objects and of the bench program, and the
mismatches of the chip's integer outputs against the integer reference (0 expected).
"""

from __future__ import annotations

import copy
import json
import struct
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen import toolchain as tc
from armloop.codegen.fixed import wrap
from armloop.codegen.intref import gravity_batch
from armloop.codegen.mulstage import _xorshift32
from armloop.codegen.quantize import F_CPU, quantize
from armloop.codegen.render import _env, context, render
from armloop.hil.cycles import SimavrError, run_elf
from armloop.hil.envelope_check import avr_check_cycles
from armloop.hil.mul_check import simavr_check
from armloop.hil.product_bench import max_rate_within, stream_on_rig
from armloop.hil.runtime_sim import measure_isr
from armloop.hil.targets.native_control import control_vectors, reference_control
from armloop.host.app.bench import section
from armloop.host.model.arm import ArmModel, load_model, model_from_dict
from armloop.host.model.resources import example

SIX_JOINT_ARM = example("six_joint_arm")
#: Joints of the ISR bench on the emulated Uno: five is the most its RAM holds with the drive
#: watch and a two-slot queue (six need the Mega).
JOINT_COUNTS = (1, 2, 4, 5)
SEQUENCES = 12
STEPS = 4
GRAVITY_POSES = 1000
RNG_SEED = 0x2545F491


def sub_arm(n: int) -> ArmModel:
    """The first ``n`` joints of the six-joint example arm (same rate, tip and plant)."""
    data = tomllib.loads(SIX_JOINT_ARM.read_text())
    data = copy.deepcopy(data)
    data["joint"] = data["joint"][:n]
    data["name"] = f"six-joint-arm-first-{n}"
    return model_from_dict(data, f"{SIX_JOINT_ARM}[:{n}]")


def _c_float(v: float) -> str:
    return f"{v:.9e}f"


def render_bench(model: ArmModel, seed: int = 1):
    """(files, vectors): the generated sources plus ``avr_control_bench.c`` and its vectors."""

    f = quantize(model)
    vec = control_vectors(model, SEQUENCES, seed, STEPS)
    vec.mode[:] = np.where(np.arange(vec.mode.size) % 5 == 4, vec.mode, 2)  # mostly TRACK
    vec.ff[:] = np.where(np.arange(vec.ff.size) % 7 == 6, vec.ff, 3)  # mostly all terms
    ctx = context(f, model)
    rows = np.concatenate([vec.q_meas, vec.q_des, vec.qd_des, vec.qdd_des], axis=1)
    ctx.update(
        seqs=SEQUENCES, steps=STEPS, gravity_poses=GRAVITY_POSES, rng_seed=RNG_SEED,
        state0=[", ".join(f"{int(v)}L" for v in r) for r in vec.state0],
        ticks=[", ".join(f"{int(v)}L" for v in r) for r in rows],
        modes=[f"{int(m)}, {int(x)}" for m, x in zip(vec.mode, vec.ff, strict=True)],
        to_rad=", ".join(_c_float(1.0 / j.counts_per_rad) for j in f.joints),
        to_rad_s=", ".join(_c_float(f.rate_hz / (j.counts_per_rad * 2**f.velocity_bits))
                           for j in f.joints),
        to_rad_s2=", ".join(_c_float(f.rate_hz**2 / (j.counts_per_rad * 2**f.accel_bits))
                            for j in f.joints),
    )
    files = render(model)
    files["avr_control_bench.c"] = _env().get_template("avr_control_bench.c.j2").render(ctx)
    return files, vec


def _avr_build(name: str, files: dict[str, str]) -> tuple[Path, dict[str, int]]:
    gcc = tc.require("avr-gcc", "install gcc-avr and avr-libc")
    size = tc.require("avr-size", "install binutils-avr")
    statics = [tc.FIRMWARE_SRC / s for s in ("fixed.h", "trig.h", "trig.c", "board_rom.h",
                                             "avr/rom.h")]
    key = tc.cache_key(["avr-control-bench", tc.tool_identity(gcc), *tc.AVR_FLAGS], statics,
                       [files[k] for k in sorted(files)])

    def build(tmp: Path) -> None:
        gen = tc.write_generated(tmp, files)
        inc = [f"-I{gen}", f"-I{tc.FIRMWARE_SRC}"]
        objs = {}
        for src in ("armloop_control.c", "armloop_control_float.c", "avr_control_bench.c"):
            obj = tmp / (src[:-2] + ".o")
            tc.run([gcc, *tc.AVR_FLAGS, *inc, "-c", str(gen / src), "-o", str(obj)])
            objs[src] = obj
        trig = tmp / "trig.o"
        tc.run([gcc, *tc.AVR_FLAGS, *inc, "-c", str(tc.FIRMWARE_SRC / "trig.c"), "-o",
                 str(trig)])
        elf = tmp / "bench.elf"
        tc.run([gcc, *tc.AVR_FLAGS, *map(str, objs.values()), str(trig), "-o", str(elf),
                 "-lm"])
        lines = []
        for label, path in (("control", objs["armloop_control.c"]), ("trig", trig),
                            ("float", objs["armloop_control_float.c"]), ("elf", elf)):
            sec = tc.parse_size(tc.run([size, "-A", str(path)]))
            text = sum(v for k, v in sec.items() if k.startswith(".text"))
            data = sum(v for k, v in sec.items() if k.startswith(".data"))
            bss = sum(v for k, v in sec.items() if k.startswith(".bss"))
            rodata = sum(v for k, v in sec.items() if k.startswith(".rodata"))
            lines.append(f"{label} {text + data + rodata} {data + bss}")
        (tmp / "sizes.txt").write_text("\n".join(lines) + "\n")

    out, _ = tc.cached_build(name, key, build)
    sizes = {}
    for line in (out / "sizes.txt").read_text().splitlines():
        label, flash, ram = line.split()
        sizes[f"{label}_flash_bytes"] = int(flash)
        sizes[f"{label}_ram_bytes"] = int(ram)
    return out / "bench.elf", sizes


def gravity_poses(n: int) -> np.ndarray:
    """The bench's on-chip gravity poses (GRAVITY_POSES, n): xorshift32 as in the C."""

    vals, _ = _xorshift32(RNG_SEED, 2 * n * GRAVITY_POSES)
    q = [wrap(vals[2 * i], 32) >> (vals[2 * i + 1] & 15) for i in range(n * GRAVITY_POSES)]
    return np.array(q, dtype=np.int64).reshape(GRAVITY_POSES, n)


def _mismatches(model: ArmModel, vec, uart: bytes) -> tuple[int, int]:
    """(control-step calls, gravity poses) whose chip outputs differ from the reference."""

    f = quantize(model)
    n = f.n
    ref = reference_control(f, vec)
    pos, bad = 0, 0
    tick = 10 * n
    for q in range(SEQUENCES):
        for k in range(STEPS):
            r = q * STEPS + k
            duty = struct.unpack_from(f"<{n}h", uart, pos)
            torque = struct.unpack_from(f"<{n}i", uart, pos + 2 * n)
            ff = struct.unpack_from(f"<{n}i", uart, pos + 6 * n)
            pos += tick
            bad += (list(duty) != list(ref.duty[r]) or list(torque) != list(ref.torque[r])
                    or list(ff) != list(ref.ff[r]))
        state = struct.unpack_from(f"<{3 * n}i", uart, pos)
        pos += 12 * n
        bad += list(state) != list(ref.state[q])
    size = 4 * n * GRAVITY_POSES
    got = np.frombuffer(uart[pos:pos + size], "<i4").reshape(GRAVITY_POSES, n)
    pos += size
    if uart[pos:pos + 1] != b"E":
        raise RuntimeError(f"control bench output malformed at byte {pos} of {len(uart)}")
    g_bad = int((got != gravity_batch(f, gravity_poses(n))).any(1).sum())
    return bad, g_bad


def measure_control_step(n: int) -> dict[str, Any]:
    """Build and run the control-step bench for ``n`` joints on simavr; figures as a dict."""

    model = sub_arm(n)
    files, vec = render_bench(model)
    elf, sizes = _avr_build(f"avr-control-{n}", files)
    run = run_elf(elf)
    if run.status != "done" or run.exit_code != 0:
        raise SimavrError(f"control bench ({n} joints) did not finish: {run.status}")
    fixed, flt, grav = run.spans[1], run.spans[2], run.spans[3]
    overhead = run.spans[0].max if 0 in run.spans else 0
    tick = F_CPU // round(model.control.rate_hz)
    bad, g_bad = _mismatches(model, vec, run.uart)
    return {
        "vectors": fixed.count,
        "mismatches_vs_integer_reference": bad,
        "gravity_poses": GRAVITY_POSES,
        "gravity_mismatches_vs_integer_reference": g_bad,
        "fixed_step_cycles_max": fixed.max - overhead,
        "fixed_step_cycles_mean": round(fixed.mean - overhead, 1),
        "fixed_step_cycles_per_joint": round((fixed.max - overhead) / n, 1),
        "float_step_cycles_max": flt.max - overhead,
        "float_step_cycles_mean": round(flt.mean - overhead, 1),
        "gravity_cycles_max": grav.max - overhead,
        "float_to_fixed_ratio": round((flt.max - overhead) / (fixed.max - overhead), 2),
        "fixed_step_share_of_1khz_tick": round((fixed.max - overhead) / tick, 4),
        "float_step_share_of_1khz_tick": round((flt.max - overhead) / tick, 4),
        **sizes,
    }


def measure_multiplies() -> dict[str, Any]:
    """The multiply routines the six-joint arm's step uses, checked and timed on simavr."""

    f = quantize(sub_arm(6))
    r = simavr_check([g.shape for g in f.gains_in_c()], randoms=1000)
    return {"vectors": r["vectors"], "mismatches_vs_reference": r["mismatches"],
            **{f"{k}_cycles_max": v for k, v in r["cycles_max"].items()}}


def measure_whole_tick(n: int) -> dict[str, Any]:
    """The runtime's whole control tick (ISR) for ``n`` joints at 1 kHz, degree-5 pieces."""

    r = measure_isr(n, stop=True)
    return {"isr_worst_cycles": r["worst_cycles"],
            "isr_cycles_per_joint": round(r["worst_cycles"] / n, 1),
            "isr_share_of_1khz_tick": r["cpu_share"], "isr_overruns": r["overruns"],
            "isr_stop_worst_cycles": r["stop_worst_cycles"],
            "isr_stop_share_of_1khz_tick": r["stop_cpu_share"],
            "isr_stop_overruns": r["stop_overruns"]}


@section("avr", "generated control step on the emulated ATmega328P (simavr), fixed vs float")
def bench_avr(quick: bool) -> dict[str, Any]:
    out: dict[str, Any] = {"target": "simavr atmega328p @ 16 MHz",
                           "arm": f"examples/{SIX_JOINT_ARM.name}"}
    for n in JOINT_COUNTS:
        out[f"joints_{n}"] = measure_control_step(n)
        out[f"joints_{n}"].update(measure_whole_tick(n))
    first, last = JOINT_COUNTS[0], JOINT_COUNTS[-1]
    out["isr_cycles_per_added_joint"] = round(
        (out[f"joints_{last}"]["isr_worst_cycles"] - out[f"joints_{first}"]["isr_worst_cycles"])
        / (last - first), 1)
    out["multiplies"] = measure_multiplies()
    out["envelope_check"] = {name: avr_check_cycles(load_model(example(name)))
                             for name in ("seed_arm", "six_joint_arm")}
    out["envelope"] = ("envelope_check: the board's load-time check of pieces (main loop, "
                       "not the tick) over planned moves, cycles per joint and state of a "
                       "piece; the per-tick part (clamps, the drive watch) is in isr_*")
    out["isr"] = ("isr_*: the runtime's whole tick (sensors, pieces, control step, safety, "
                  "outputs, entry and exit) on n seed-like joints at 1 kHz, degree-5 pieces, "
                  "worst over a move (isr_stop_*: over the same move stopped halfway); "
                  "isr_cycles_per_added_joint: the slope from 1 to 5 joints; "
                  f"target {1000} cycles per joint and 40 % of a 1 kHz tick")
    return out


# ----------------------------------------------------------------------------- product firmware

#: Joint counts of the product-firmware bench per board: as many as it has PWM pins for
#: (four on the Uno: Timer0 and Timer2; six on the Mega); --quick: the ends.
PRODUCT_JOINTS = {"uno": (1, 2, 3, 4), "mega": (1, 2, 3, 4, 5, 6)}
PRODUCT_QUICK = {"uno": (1, 4), "mega": (1, 6)}
#: The Uno's joint wiring (docs/wiring.md): encoder A, B, PWM, direction; the Mega's is the
#: six-joint example's own.
UNO_WIRING = ((2, 4, 5, 7), ("A0", "A1", 6, 8), (12, 13, 3, 9), ("A2", "A3", 11, 10))
CPU_SHARE_LIMIT = 0.40


def wired_sub_arm(n: int, board: str) -> ArmModel:
    """The first ``n`` joints of the six-joint example arm, wired to ``board``'s pins."""
    data = copy.deepcopy(tomllib.loads(SIX_JOINT_ARM.read_text()))
    data["joint"] = data["joint"][:n]
    if board != "mega":
        for j, (a, b, pwm, d) in zip(data["joint"], UNO_WIRING, strict=False):
            j["pins"] = {"encoder_a": a, "encoder_b": b, "pwm": pwm, "dir": d}
    data["name"] = f"six-joint-arm-first-{n}-{board}"
    return model_from_dict(data, f"{SIX_JOINT_ARM}[:{n}] on the {board}")


def measure_product(n: int, board: str) -> dict[str, Any]:
    """The product firmware of :func:`wired_sub_arm` on the emulated board while a move
    streams (``armloop.hil.product_bench.stream_on_rig``)."""
    r = stream_on_rig(wired_sub_arm(n, board), board)
    worst = r["worst_cycles"] or 0
    r["max_rate_hz_within_40pct"] = max_rate_within(worst, CPU_SHARE_LIMIT)
    return r


def product_table(out: dict[str, Any], counts: dict[str, tuple[int, ...]]) -> list[str]:
    """The avr_product figures as text rows (``armloop bench`` prints them)."""
    lines = [f"{'board':5} {'n':>2} {'incl.':>6} {'excl.':>6} {'share':>6} {'40% up to':>10} "
             f"{'flash':>6} {'RAM':>5} {'queue':>5}  link"]
    for board, joints in counts.items():
        for n in joints:
            r = out[board][f"joints_{n}"]
            link = r["link"]
            state = ("clean" if not link["naks"] and not link["retransmissions"]
                     and not r["ring_drops"] else
                     f"{sum(link['naks'].values())} NAK, {link['retransmissions']} retx, "
                     f"{r['ring_drops']} bytes dropped")
            if r["stream_error"]:
                state += f"; ended {r['final_state']}: {r['stream_error'].split(':')[0]}"
            lines.append(f"{board:5} {n:>2} {r['worst_cycles']:>6} "
                         f"{r['exclusive_worst_cycles']:>6} {r['cpu_share']:>6.1%} "
                         f"{r['max_rate_hz_within_40pct']:>7} Hz {r['flash_bytes']:>6} "
                         f"{r['ram_bytes']:>5} {r['queue_depth']:>5}  {state}")
        lines.append(f"{board}: {out[board]['max_joints_within_40pct_at_arm_rate']} joints "
                     "within 40 % of the CPU at the arm's rate (inclusive)")
    return lines


@section("avr_product", "the product firmware's whole tick on the emulated Uno and Mega "
         "while a move streams (link and telemetry on)")
def bench_avr_product(quick: bool, boards: dict[str, tuple[int, ...]] | None = None
                      ) -> dict[str, Any]:
    counts = boards or (PRODUCT_QUICK if quick else PRODUCT_JOINTS)
    out: dict[str, Any] = {"arm": f"examples/{SIX_JOINT_ARM.name}, first n joints at its "
                           f"{load_model(SIX_JOINT_ARM).control.rate_hz:g} Hz"}
    for board, joints in counts.items():
        rows: dict[str, Any] = {}
        for n in joints:
            rows[f"joints_{n}"] = measure_product(n, board)
        fits = [r["joints"] for r in rows.values() if r["cpu_share"] <= CPU_SHARE_LIMIT]
        rows["max_joints_within_40pct_at_arm_rate"] = max(fits) if fits else 0
        out[board] = rows
    out["table"] = product_table(out, counts)
    out["figures"] = (
        "worst_cycles: the control tick's worst span, first instruction of its vector to "
        "reti, with the interrupt handlers that nest inside it (the UART's receiver, the "
        "encoders' pin changes; the transmitter waits for the tick's end); "
        "exclusive_worst_cycles: the same less those handlers; over every tick from the "
        "handshake's end to the end of a trapezoid move streamed by the host with the "
        "default telemetry on, the arm at the pins (arm_at_pins); cpu_share: worst_cycles over the "
        "arm's tick period; max_rate_hz_within_40pct: the rate at which worst_cycles is "
        f"{CPU_SHARE_LIMIT:.0%} of the period; flash/RAM from avr-size; queue_depth: "
        "piece slots; link: the host's counters (NAKs, retransmissions); ring_drops: "
        "bytes the UART receive ring dropped")
    return out


if __name__ == "__main__":  # python -m armloop.host.app.bench_avr

    print(json.dumps(bench_avr(False), indent=2))
