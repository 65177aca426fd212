"""C integer semantics in Python: the vocabulary of every integer reference.

Python integers are unbounded and ``//`` floors; C integers have a width, ``/``
truncates toward zero and signed overflow is undefined. The firmware therefore
does every wrapping operation in the unsigned type of the same width (defined:
modulo 2**bits) and converts back (gcc defines that conversion as modulo too).
The functions here reproduce exactly those expressions, one function per C
helper in ``firmware/src/fixed.h`` (named in each docstring).

All scalar functions take and return Python ``int``. The ``*_np`` variants are the
same operations on numpy ``int64``/``uint64`` arrays, used to check large batches.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "INT_RANGES",
    "add_wrap",
    "asr",
    "c_div",
    "c_mod",
    "mul_wide",
    "mulhi_s32_u16",
    "mulhi_s32_u16_np",
    "rshift_round",
    "saturate",
    "shl_wrap",
    "sub_wrap",
    "wrap",
    "wrap_np",
]


def _range(bits: int, signed: bool) -> tuple[int, int]:
    if signed:
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


#: (min, max) of the C fixed-width types, keyed by their C names.
INT_RANGES: dict[str, tuple[int, int]] = {
    f"{'' if s else 'u'}int{b}_t": _range(b, s) for b in (8, 16, 32, 64) for s in (True, False)
}


def wrap(x: int, bits: int, signed: bool = True) -> int:
    """``x`` reduced modulo ``2**bits`` into the C type's range (two's complement)."""
    x &= (1 << bits) - 1
    if signed and x >> (bits - 1):
        x -= 1 << bits
    return x


def saturate(x: int, bits: int, signed: bool = True) -> int:
    """``x`` clamped to the C type's range (``fx_sat*``)."""
    lo, hi = _range(bits, signed)
    return lo if x < lo else hi if x > hi else x


def add_wrap(a: int, b: int, bits: int, signed: bool = True) -> int:
    """``(T)((U)a + (U)b)``: addition that wraps at the width (``fx_add_wrap*``)."""
    return wrap(a + b, bits, signed)


def sub_wrap(a: int, b: int, bits: int, signed: bool = True) -> int:
    """``(T)((U)a - (U)b)`` (``fx_sub_wrap*``)."""
    return wrap(a - b, bits, signed)


def shl_wrap(x: int, n: int, bits: int, signed: bool = True) -> int:
    """``(T)((U)x << n)``, 0 <= n < bits (``fx_shl_wrap*``)."""
    if not 0 <= n < bits:
        raise ValueError(f"shift {n} out of range for {bits} bits")
    return wrap(x << n, bits, signed)


def asr(x: int, n: int, bits: int = 64) -> int:
    """``x >> n`` on a signed C value: arithmetic (gcc), i.e. floor(x / 2**n).

    ``x`` is first wrapped to ``bits`` as the C operand would be.
    """
    if not 0 <= n < bits:
        raise ValueError(f"shift {n} out of range for {bits} bits")
    return wrap(x, bits) >> n  # Python's >> on int floors, as gcc's arithmetic shift does


def rshift_round(x: int, n: int, bits: int = 32) -> int:
    """``(T)((U)x + ((U)1 << (n - 1))) >> n``: round half up, the add wraps (``fx_rshr*``)."""
    if not 1 <= n < bits:
        raise ValueError(f"shift {n} out of range for {bits} bits")
    return wrap(x + (1 << (n - 1)), bits) >> n


def c_div(a: int, b: int) -> int:
    """C ``a / b`` on integers: the quotient truncated toward zero (``b != 0``)."""
    if b == 0:
        raise ZeroDivisionError("C division by zero is undefined")
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


def c_mod(a: int, b: int) -> int:
    """C ``a % b``: the remainder has the sign of ``a``; ``a == b * c_div(a, b) + c_mod(a, b)``."""
    return a - b * c_div(a, b)


def mul_wide(a: int, b: int, bits: int = 32, signed: bool = True) -> int:
    """``(T)a * (T)b`` in a type of ``bits`` that holds the full product (e.g. 16x16 -> 32).

    Raises if the product would not fit, because then the C expression overflows.
    """
    p = a * b
    lo, hi = _range(bits, signed)
    if not lo <= p <= hi:
        raise OverflowError(f"{a} * {b} does not fit {bits} bits")
    return p


def mulhi_s32_u16(a: int, u: int) -> int:
    """floor(a * u / 2**16) for int32 ``a`` and uint16 ``u`` (``fx_mulhi_s32_u16``).

    The C splits ``a`` into a signed high and an unsigned low half so that it needs
    only two 16x16 -> 32 products (cheap on the AVR) and never overflows::

        (int32_t)(int16_t)(a >> 16) * u + (int32_t)(((uint32_t)(uint16_t)a * u) >> 16)

    That sum is exactly floor(a * u / 2**16); this function computes it that way.
    """
    a = wrap(a, 32)
    u = wrap(u, 16, signed=False)
    hi = a >> 16
    lo = a & 0xFFFF
    return hi * u + ((lo * u) >> 16)


# ----------------------------------------------------------------------------- numpy


def wrap_np(x: np.ndarray, bits: int, signed: bool = True) -> np.ndarray:
    """Element-wise :func:`wrap` for integer arrays (returns int64, or uint64 for u64)."""
    x = np.asarray(x)
    if bits == 64:
        return x.astype(np.int64 if signed else np.uint64)
    u = x.astype(np.uint64) & np.uint64((1 << bits) - 1)
    s = u.astype(np.int64)
    if signed:
        s = np.where(s >= (1 << (bits - 1)), s - (1 << bits), s)
    return s


def mulhi_s32_u16_np(a: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Element-wise :func:`mulhi_s32_u16` (int64 arrays hold every intermediate exactly)."""
    a = wrap_np(a, 32)
    u = wrap_np(u, 16, signed=False)
    return (a >> 16) * u + (((a & 0xFFFF) * u) >> 16)
