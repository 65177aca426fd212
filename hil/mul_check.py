"""The multiply shapes of :mod:`armloop.codegen.mulstage` run on the emulated ATmega328P.

:func:`simavr_check` compiles every shape's C routine into a test program, runs it on
simavr and compares each result with the integer reference: 0 mismatches is the bar.
"""

from __future__ import annotations

import struct

from armloop.codegen import toolchain as tc
from armloop.codegen.mulstage import c_functions, edge_vectors, random_vectors, reference
from armloop.codegen.render import _env
from armloop.hil.cycles import SimavrError, run_elf


def simavr_check(shapes, randoms: int = 2000, seed: int = 0x2545F491) -> dict:
    """Run ``fx_mulhi_s32_u16`` and each shape on the emulated ATmega328P.

    Each routine gets :func:`edge_vectors` plus ``randoms`` xorshift32 vectors
    (:func:`random_vectors`); returns ``{"vectors", "mismatches", "cycles_max":
    {routine: worst cycles}}`` against :func:`reference`.
    """
    shapes = sorted(set(shapes))
    routines = [None, *shapes]
    rows = []
    state = seed
    for s in routines:
        nk = 2 if s is None else s.nk
        mask = (1 << (8 * nk)) - 1
        rnd, state = random_vectors(state, randoms, mask)
        if s is None:
            expr, k_type = "fx_mulhi_s32_u16(x, k)", "uint16_t"
        else:
            expr, k_type = f"{s.name}(({s.x_type})x, k)", s.k_type
        ex, ek = edge_vectors(s)
        rows.append({"edge_x": ex, "edge_k": ek, "edges": [(x, k) for x in ex for k in ek],
                     "randoms": randoms, "rnd": rnd, "expr": expr,
                     "k_type": k_type, "k_mask": mask})
    src = _env().get_template("avr_mul_check.c.j2").render(
        seed=seed, functions=c_functions(shapes), routines=rows)
    gcc = tc.require("avr-gcc", "install gcc-avr and avr-libc")
    key = tc.cache_key(["avr-mul-check", tc.tool_identity(gcc), *tc.AVR_FLAGS],
                       [tc.FIRMWARE_SRC / "fixed.h"], [src])

    def build(tmp):
        (tmp / "mul_check.c").write_text(src)
        tc.run([gcc, *tc.AVR_FLAGS, f"-I{tc.FIRMWARE_SRC}", str(tmp / "mul_check.c"),
                 "-o", str(tmp / "mul_check.elf")])

    out, _ = tc.cached_build("avr-mul-check", key, build)
    run = run_elf(out / "mul_check.elf")
    total = sum(len(r["edges"]) + randoms for r in rows)
    if run.status != "done" or run.exit_code != 0:
        raise SimavrError(f"multiply check did not finish: {run.status}")
    if len(run.uart) != 4 * total + 1 or run.uart[-1:] != b"E":
        raise SimavrError(f"multiply check output malformed ({len(run.uart)} bytes)")
    got = struct.unpack(f"<{total}i", run.uart[:-1])
    bad, pos, cycles = 0, 0, {}
    overhead = run.spans[0].max if 0 in run.spans else 0
    for r, (s, row) in enumerate(zip(routines, rows, strict=True)):
        for x, k in row["edges"] + row["rnd"]:
            bad += got[pos] != reference(s, x, k)
            pos += 1
        cycles["fx_mulhi_s32_u16" if s is None else s.name] = run.spans[r + 1].max - overhead
    return {"vectors": total, "mismatches": bad, "cycles_max": cycles}
