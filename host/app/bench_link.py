"""Link benchmarks: the host's cost per piece, and the round trip to the native board.

:func:`link_bench` returns the figures ``armloop bench`` prints: the host-side cost of
one piece (quantize, pack into PIECE frames with CRC and COBS, and the session's send
and ACK handling, in µs, best of several repeats on this machine) and the round-trip
latency of a sequenced frame to its ACK over the pty to the real native board
(``board_native``, real time), median and 95th percentile in ms.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from armloop.codegen.pieces_fixed import quantize_trajectory
from armloop.hil.targets.native_board import NativeBoard
from armloop.host.link.framing import FrameDecoder
from armloop.host.link.messages import MESSAGES, PROTOCOL_VERSION, Ack, Banner, move_messages
from armloop.host.link.session import BoardLink
from armloop.host.model.arm import load_model
from armloop.host.model.errors import ArmloopError
from armloop.host.model.resources import example
from armloop.host.model.trajectory.sync import plan_joint_move


class _LoopbackPort:
    """A port that answers every sequenced frame at once with an ACK (for timing only)."""

    def __init__(self) -> None:

        self.decoder = FrameDecoder()
        self.rx = bytearray()
        self.tx = 0

    @property
    def in_waiting(self) -> int:
        return len(self.rx)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self.rx[:size])
        del self.rx[:size]
        return out

    def write(self, data: bytes) -> int:

        for f in self.decoder.feed(data):
            if MESSAGES[f.header.type].SEQUENCED:
                self.tx += 1
                self.rx += Ack(f.header.seq, 8).encode(seq=self.tx & 0xFFFF)
        return len(data)

    def close(self) -> None:
        pass


def _six_joint_pieces() -> tuple[Any, list]:

    jt = plan_joint_move(np.zeros(6), np.array([1.5, -1.0, 0.8, -0.5, 1.2, 0.3]), 1.0, 2.0,
                         10.0, profile="scurve")
    pp = jt.to_pieces()
    return pp, quantize_trajectory(pp, 65536 / (2 * math.pi), 1000.0)


def host_cost_per_piece(repeats: int = 5) -> dict[str, float]:
    """µs per piece of a 6-joint S-curve move at 1 kHz: quantize, frame, session send."""

    pp, pieces = _six_joint_pieces()
    frames = move_messages(pieces)

    def best(fn) -> float:
        t = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            t = min(t, time.perf_counter() - t0)
        return t / len(pieces) * 1e6

    def session() -> None:
        link = BoardLink(_LoopbackPort())
        link.banner = Banner(PROTOCOL_VERSION, 1, 1, bytes(16), 2, 1000000, 6, 8, 58, 1, 1)
        link.transport.credits = 1 << 30
        for m in frames:
            while not link.can_send(False):
                link.poll(0.0)
            link.send_sequenced(m, "PIECE")
        while link.in_flight:
            link.poll(0.0)

    quant = best(lambda: quantize_trajectory(pp, 65536 / (2 * math.pi), 1000.0))
    frame = best(lambda: [m.encode(seq=1) for m in move_messages(pieces)])
    sess = best(session)
    return {"pieces": len(pieces), "frames": len(frames), "quantize_us_per_piece": quant,
            "frame_us_per_piece": frame, "session_us_per_piece": sess,
            "total_us_per_piece": quant + frame + sess}


def native_round_trip(samples: int = 200) -> dict[str, float]:
    """Round trip (ms) of a sequenced frame to its ACK over the pty to ``board_native``.

    The frame is ``TELEMETRY_RATE`` with the default periods (it changes nothing); each
    is sent when the previous one has been ACKed, so every sample is a lone frame.
    """


    model = load_model(example("seed_arm"))
    with NativeBoard(model) as board:
        link = BoardLink.open(board.port, model, "seed_arm.toml")
        try:
            for _ in range(samples):
                n = link.send_sequenced(link.telemetry_rate(), "TELEMETRY_RATE")
                link.wait_acked(n, 5.0)
        finally:
            link.close()
    rtt = np.array(link.stats.rtt_samples) * 1e3
    return {"samples": int(rtt.size), "rtt_median_ms": float(np.median(rtt)),
            "rtt_p95_ms": float(np.percentile(rtt, 95)), "rtt_max_ms": float(rtt.max()),
            "rto_ms": link.rto.rto * 1e3}


def link_bench(quick: bool = False) -> dict[str, Any]:
    """Both figures; ``quick``: fewer repeats and round trips. The native board needs a
    host C compiler: without one the round trip says why it is absent."""

    out: dict[str, Any] = {"host": host_cost_per_piece(2 if quick else 5)}
    try:
        out["native_round_trip"] = native_round_trip(50 if quick else 200)
    except (ArmloopError, ImportError) as exc:
        out["native_round_trip"] = {"absent": str(exc)}
    return out
