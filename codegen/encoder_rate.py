"""How fast the board's quadrature decoder can be driven: the refusal at build time.

The decoder (``firmware/src/avr/hal_encoder.c``) reads both inputs of an encoder in a
pin-change interrupt; two changes between two reads are a missed edge, which latches
ENCODER. How long a change may wait for its interrupt grows with the tick's
interrupts-off spans, so with the joints the tick runs. Measured on simavr with the real
firmware (an encoder driven by the rig's quadrature stimulus, the tick running):

* 1 joint at 200 Hz: an edge every 300 cycles followed, every 200 missed
  (``tests/test_runtime.py``); 1 joint at 1 kHz (generated seed 1059): 300 followed;
* 4 joints at 800 Hz (generated seed 1004): 450 followed, 400 missed
  (``tests/test_encoder_rate.py``).

:func:`min_edge_cycles` is the line through the followed figures, ``250 + 50·n`` cycles
for n joints (5 and 6 joints extrapolated). The edges of every quadrature joint at its
``v_max`` (one edge per count with 4x decoding) are summed: the interrupts of different
encoders queue behind each other.
"""

from __future__ import annotations

import math

from armloop.codegen.quantize import F_CPU
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError

EDGE_CYCLES_BASE = 250
EDGE_CYCLES_PER_JOINT = 50


class EncoderRateError(ArmloopError):
    """The quadrature encoders at ``v_max`` give edges faster than the board follows."""


def min_edge_cycles(joints: int) -> int:
    """Cycles between two edges the decoder follows on a board running ``joints``."""
    return EDGE_CYCLES_BASE + EDGE_CYCLES_PER_JOINT * joints


def edge_rate_limit(model: ArmModel) -> float:
    """Edges per second (all quadrature joints together) the board follows."""
    return F_CPU / min_edge_cycles(model.n)


def joint_edge_rates(model: ArmModel) -> list[float]:
    """Edges per second of each joint at ``v_max`` (0 for a potentiometer)."""
    return [j.limits.v_max * j.encoder.counts / (2 * math.pi)
            if j.encoder.kind == "quadrature" else 0.0 for j in model.joints]


def check_encoder_rates(model: ArmModel) -> None:
    """:class:`EncoderRateError` naming the fastest joint and the fix when the encoders'
    edges at ``v_max`` exceed :func:`edge_rate_limit`."""
    rates = joint_edge_rates(model)
    limit = edge_rate_limit(model)
    total = sum(rates)
    if total <= limit:
        return
    k = max(range(model.n), key=lambda i: rates[i])
    j = model.joints[k]
    others = total - rates[k]
    room = max(limit - others, 0.0)
    bits = math.floor(math.log2(room * 2 * math.pi / j.limits.v_max)) if room > 0 else 0
    v_ok = room * 2 * math.pi / j.encoder.counts
    raise EncoderRateError(
        f"joint '{j.name}': its {j.encoder.bits}-bit quadrature encoder gives "
        f"{rates[k]:,.0f} edges/s at v_max {j.limits.v_max:g} rad/s"
        + (f" (the other encoders {others:,.0f})" if others else "")
        + f", more than the {limit:,.0f} edges/s the board's decoder follows with "
        f"{model.n} joint(s) (an edge every {min_edge_cycles(model.n)} cycles, measured on "
        "simavr; a missed edge latches ENCODER): use fewer encoder bits"
        + (f" (at most {bits})" if bits > 0 else "")
        + f" or a lower v_max (at most {v_ok:.3g} rad/s with these bits)")


__all__ = ["EncoderRateError", "check_encoder_rates", "edge_rate_limit", "joint_edge_rates",
           "min_edge_cycles"]
