"""The product firmware on the emulated board while the host streams a move to it.

:func:`stream_on_rig` builds the model's product firmware (the serial link in, as it is
flashed) for a board, runs it on the simavr rig (``hil/rig``; the Uno's ATmega328P or the
Mega's ATmega2560), opens the link over the rig's pty with the default telemetry on,
streams an S-curve and reads the rig's tick statistics: the control tick's worst cycles
*including* the interrupt handlers that nest inside it (the UART's receive and transmit
interrupts, pin changes) and *exclusive* of them, and the link's counters (NAKs,
retransmissions).

The host's timers (retransmission timeout, heartbeats, link loss) run on the rig's
emulated clock (``RigOptions.clock_file``): the emulator runs slower than real time on a
loaded machine, and a host on wall time would see a board several times slower than the
chip and retransmit frames the board has not had the time to answer. On the emulated
clock the host is simply a fast host.

By default the arm is at the pins (the rig in lockstep with the plant,
:class:`armloop.hil.cosim.PinLoop` in a thread of its own, as ``armloop hil`` and the demo run
it): the encoders' pin changes nest in the tick as well, and the tick takes the paths of a
tracking arm, the worse case (six joints on the Mega: about 450 cycles more than without).
``arm=False``: the chip alone, the drive watch's thresholds beyond the run
(:func:`armloop.hil.runtime_sim.without_arm`), no plant loop, the emulator at its full speed.
"""

from __future__ import annotations

import math
import tempfile
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from armloop.codegen.firmware_build import build_firmware, load_board, wired_board
from armloop.hil.cosim import CosimError, PinLoop, PinPlant, start_rig
from armloop.hil.moves import start_pose
from armloop.hil.runtime_sim import without_arm
from armloop.hil.session import elf_symbols, run_quietly, wait_ticks
from armloop.hil.simavr_rig import F_CPU, RigOptions, SimavrRig
from armloop.host.link.session import BoardLink
from armloop.host.link.streamer import fixed_pieces, stream_move
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError
from armloop.host.model.trajectory.sync import plan_for_model

#: Emulated seconds the handshake may take (the chip boots from reset on the port's open).
HANDSHAKE_S = 5.0


#: Emulated seconds the arm's rig runs before the host opens the port (the boot hold).
BOOT_S = 0.05
#: Wall seconds within which the plant loop must reach a tick it is waited for.
LOOP_WAIT_S = 60.0


def bench_target(model: ArmModel, reach: float = 1.0,
                 q0: Sequence[float] | None = None) -> list[float]:
    """A move from ``q0`` (default the zero pose) for every joint: alternately up and down by
    ``reach`` rad, at most half the room to the limit on that side (rad, absolute)."""
    out = []
    for i, j in enumerate(model.joints):
        base = 0.0 if q0 is None else float(q0[i])
        up = i % 2 == 0
        room = j.limits.q_max - base if up else base - j.limits.q_min
        out.append(base + (1 if up else -1) * max(0.0, min(reach, 0.5 * room)))
    return out


def stream_on_rig(model: ArmModel, board: str | None = None,
                  target: Sequence[float] | None = None, profile: str = "trapezoid",
                  timeout_s: float = 600.0, arm: bool = True) -> dict[str, Any]:
    """Stream a ``profile`` move from the arm's power-up pose (:func:`armloop.hil.moves.start_pose`;
    the zero pose with ``arm=False``) to ``target`` (rad; default :func:`bench_target`) to
    the product firmware on the emulated ``board`` (default: the one the arm is wired
    for), with the arm at the pins unless ``arm=False``. Returns the board, joints, rate,
    the firmware's sizes and queue depth, the stream's result, the link's counters and the
    tick's figures (``worst_cycles`` inclusive of nested interrupts,
    ``exclusive_worst_cycles`` not; cycles at 16 MHz, over the ticks from the handshake's
    end to the move's end). A move the board ends early (an underrun of a queue too short
    for the pieces, a refusal) is reported in ``stream_error`` with the figures up to
    there; ``ring_drops``: bytes the UART receive ring had no room for
    (``uart_rx_dropped``); ``stack_bytes``: the deepest stack of the whole run (bytes
    below the top of RAM), ``stack_reserve`` the board's."""
    board = board or wired_board(model)
    b = load_board(board)
    m = model if arm else without_arm(model)
    fw = build_firmware(m, b)
    drop_addr = elf_symbols(fw.elf)[(None, "uart_rx_dropped")][0]
    q0 = start_pose(m) if arm else np.zeros(m.n)
    q1 = list(target) if target is not None else bench_target(m, q0=q0)
    pieces = fixed_pieces(m, plan_for_model(m, q0, q1, profile).to_pieces())
    wall0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="armloop-product-") as tmp:
        clock = Path(tmp) / "clock"
        if arm:
            pp = PinPlant(m, q0, board=board)
            rig = start_rig(m, fw.elf, pp, board=board,
                            rig_options={"clock_file": clock, "peek": (drop_addr,)})
            loop = PinLoop(m, rig, pp, 1 << 40)
            thread = threading.Thread(target=run_quietly, args=(loop,), name="pin-loop",
                                      daemon=True)
            thread.start()
        else:
            rig = SimavrRig(fw.elf, options=RigOptions(mcu=b.mcu, hold=True, reset_on_open=True,
                                                       clock_file=clock, peek=(drop_addr,)))
            rig.start()
            loop = thread = None
        try:
            if loop is not None:
                wait_ticks(loop, round(BOOT_S * m.control.rate_hz), LOOP_WAIT_S)
            link = BoardLink.open(rig.pty, m, model.name, clock=rig.clock,
                                  handshake_timeout=HANDSHAKE_S)
            error = None
            try:
                link.prepare(timeout=HANDSHAKE_S)
                rig.clear_stats()
                try:
                    result = stream_move(link, pieces, timeout=timeout_s).as_dict()
                except ArmloopError as exc:
                    error = f"{type(exc).__name__}: {exc}"
                    result = {"final_state": link.state_name(), "stats": link.stats.as_dict()}
                if loop is None:
                    stats = rig.stats(timeout=60.0)
            finally:
                link.close()
            emulated = rig.clock()
            if loop is not None:
                loop.limit = loop.k  # the plant loop ends at the next exchange
                thread.join(60.0)
                if loop.error is not None:
                    raise CosimError(f"co-simulation: {loop.error}")
            report = rig.quit()
            if loop is not None:
                stats = {"tick": report.tick}
            drops = report.peeks.get(drop_addr)
        finally:
            if loop is not None:
                loop.limit = min(loop.limit, loop.k)
            rig.close()
    tick = stats.get("tick", {})
    period = F_CPU / model.control.rate_hz
    link_stats = dict(result.get("stats", {}))
    link_stats.pop("rtt_samples", None)
    return {
        "board": b.name, "mcu": b.mcu, "joints": model.n, "rate_hz": model.control.rate_hz,
        "arm_at_pins": arm, "profile": profile, "pieces": len(pieces),
        "move_ticks": sum(p.ticks for p in pieces),
        "flash_bytes": fw.flash, "ram_bytes": fw.ram, "flash_budget": fw.flash_budget,
        "ram_budget": fw.ram_budget, "queue_depth": fw.queue_depth,
        "ticks": tick.get("count"), "tick_cycles": round(period),
        "worst_cycles": tick.get("worst_cycles"),
        "exclusive_worst_cycles": tick.get("exclusive_worst_cycles"),
        "nested_worst_cycles": tick.get("nested_worst_cycles"),
        "mean_cycles": tick.get("mean_cycles"),
        "cpu_share": round(tick.get("worst_cycles", 0) / period, 4),
        "exclusive_cpu_share": round(tick.get("exclusive_worst_cycles", 0) / period, 4),
        "skipped_periods": tick.get("skipped_periods"),
        "final_state": result.get("final_state"), "stream_error": error,
        "ring_drops": drops,
        # the deepest stack of the run (SP after every instruction) and the RAM kept for it
        "stack_bytes": report.stack_bytes, "stack_reserve": b.stack_reserve,
        "link": {k: link_stats.get(k) for k in ("frames_sent", "bytes_sent", "sequenced_sent",
                                                 "retransmissions", "timeouts",
                                                 "report_retransmits", "copies_sent",
                                                 "checking_acks", "naks",
                                                 "frames_received", "board_frames_lost")},
        "emulated_s": round(emulated, 3), "wall_s": round(time.perf_counter() - wall0, 2),
    }


def max_rate_within(cycles: int, share: float = 0.40, f_cpu: int = F_CPU) -> float:
    """The highest control rate (Hz) at which a tick of ``cycles`` stays within ``share``
    of the CPU."""
    return math.floor(share * f_cpu / cycles) if cycles else math.inf


__all__ = ["bench_target", "max_rate_within", "stream_on_rig"]
