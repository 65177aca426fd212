"""Constant-multiply stages of the generated C: shapes, their integer reference, their C.

A stage computes ``y = floor(sext(x) · k / 2^(8·sb))`` wrapped to int32, where
``sext(x)`` is the low ``nx`` bytes of x read as a signed number and ``k`` is an
unsigned constant of ``nk`` bytes. Every shift is a whole number of bytes, so on the
AVR it costs no shift instructions at all: :func:`c_function` renders one inline-asm
routine per shape that sums the byte products of the hardware ``MUL`` at their byte
offsets (``nx·nk`` multiplies), keeping only the product bytes the result needs, and
a plain-C version (64-bit product) for every other compiler. Both have exactly the
semantics of :meth:`Shape.apply`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armloop.codegen.fixed import wrap, wrap_np

_LETTERS = "ABCD"


def sext(x: int, nbytes: int) -> int:
    """The low ``nbytes`` bytes of x as a signed number."""
    return wrap(x, 8 * nbytes)


def x_bytes_for(x_max: int) -> int:
    """Fewest bytes (1..4) of a signed value that hold every x with |x| <= x_max."""
    for nb in (1, 2, 3, 4):
        if x_max <= (1 << (8 * nb - 1)) - 1:
            return nb
    raise ValueError(f"|x| <= {x_max} does not fit int32")


@dataclass(frozen=True, order=True)
class Shape:
    """``nx`` signed input bytes, ``nk`` unsigned constant bytes, result = product >> 8·sb."""

    nx: int
    nk: int
    sb: int

    def __post_init__(self) -> None:
        ok = 1 <= self.nx <= 4 and 1 <= self.nk <= 3 and 0 <= self.sb <= 5
        if not (ok and self.sb < self.nx + self.nk):
            raise ValueError(f"unsupported multiply shape {self}")

    @property
    def name(self) -> str:
        return f"fx_gain_s{8 * self.nx}_u{8 * self.nk}_r{8 * self.sb}"

    @property
    def k_type(self) -> str:
        return "uint8_t" if self.nk == 1 else "uint16_t" if self.nk == 2 else "uint32_t"

    @property
    def x_type(self) -> str:
        return {1: "int8_t", 2: "int16_t"}.get(self.nx, "int32_t")

    def apply(self, x: int, k: int) -> int:
        """Integer reference of the C routine."""
        return wrap((sext(x, self.nx) * k) >> (8 * self.sb), 32)

    def apply_np(self, x: np.ndarray, k: int) -> np.ndarray:
        """Vectorised :meth:`apply` (needs |sext(x)·k| < 2^63: nx + nk <= 7 bytes holds)."""
        xs = wrap_np(np.asarray(x, dtype=np.int64), 8 * self.nx)
        return wrap_np((xs * np.int64(k)) >> (8 * self.sb), 32)

    def call(self, x: str, k: int) -> str:
        """C expression applying this shape to the int32 expression ``x``."""
        return f"{self.name}(({self.x_type})({x}), {k}u)"


def _asm_lines(s: Shape) -> tuple[list[str], int]:
    """The instructions of shape ``s`` and the number of low scratch bytes they need."""
    top = min(s.nx + s.nk, s.sb + 4)  # product bytes [0, top) feed the result
    lo_start = 0 if s.sb == 0 else 1  # byte 0 holds one term and never carries
    n_lo = max(0, s.sb - lo_start)

    def loc(b: int) -> str:
        if b >= s.sb:
            return f"%{_LETTERS[b - s.sb]}[y]"
        return f"%{_LETTERS[b - lo_start]}[lo]" if n_lo > 1 else "%[lo]"

    def pair_ok(b: int) -> bool:  # movw target: an even byte of a multi-byte operand
        if b >= s.sb:
            return (b - s.sb) % 2 == 0 and b + 1 < top
        return n_lo > 1 and (b - lo_start) % 2 == 0 and b + 1 < s.sb

    touched = [False] * top
    out = ["clr %[z]"]
    prods = sorted((i + j, i, j) for i in range(s.nx) for j in range(s.nk) if i + j < top)
    for pos, i, j in prods:
        out.append(f"mul %{_LETTERS[i]}[x], %{_LETTERS[j]}[k]")
        hi = pos + 1
        use_lo = pos >= lo_start
        use_hi = hi < top
        if use_lo and use_hi and not touched[pos] and not touched[hi] and pair_ok(pos):
            out.append(f"movw {loc(pos)}, r0")
            touched[pos] = touched[hi] = True
            continue
        carry = False
        if use_lo:
            if touched[pos]:
                out.append(f"add {loc(pos)}, r0")
                carry = True
            else:
                out.append(f"mov {loc(pos)}, r0")
                touched[pos] = True
        if not use_hi:
            continue
        if not touched[hi]:
            out.append(f"mov {loc(hi)}, r1")
            touched[hi] = True
            if carry:  # r1 <= 0xFE, so r1 + carry never carries on
                out.append(f"adc {loc(hi)}, %[z]")
            continue
        out.append(f"{'adc' if carry else 'add'} {loc(hi)}, r1")
        for b in range(hi + 1, top):
            if not touched[b]:
                out.append(f"clr {loc(b)}")  # eor leaves the carry flag alone
                out.append(f"adc {loc(b)}, %[z]")
                touched[b] = True
                break
            out.append(f"adc {loc(b)}, %[z]")
    assert all(touched[lo_start:]), s
    # x < 0: x = x_u - 2^(8 nx), so the product loses k << 8 nx
    if s.nx < top:
        out.append(f"sbrs %{_LETTERS[s.nx - 1]}[x], 7")
        out.append("rjmp 1f")
        first = True
        for b in range(s.nx, top):
            j = b - s.nx
            src = f"%{_LETTERS[j]}[k]" if j < s.nk else "%[z]"
            out.append(f"{'sub' if first else 'sbc'} {loc(b)}, {src}")
            first = False
        out.append("1:")
    # result bytes above the product: its sign
    if top - s.sb < 4:
        first = top - s.sb
        out.append(f"mov %{_LETTERS[first]}[y], {loc(top - 1)}")
        out.append(f"lsl %{_LETTERS[first]}[y]")
        out.append(f"sbc %{_LETTERS[first]}[y], %{_LETTERS[first]}[y]")
        for b in range(first + 1, 4):
            out.append(f"mov %{_LETTERS[b]}[y], %{_LETTERS[first]}[y]")
    out.append("clr __zero_reg__")
    return out, n_lo


def c_function(s: Shape) -> str:
    """The C definition of shape ``s``: AVR inline asm, plain C elsewhere."""
    lines, n_lo = _asm_lines(s)
    lo_type = {0: "", 1: "uint8_t", 2: "uint16_t"}.get(n_lo, "uint32_t")
    body = "\n".join(f'        "{ln}\\n\\t"' for ln in lines[:-1]) + f'\n        "{lines[-1]}"'
    outs = ['[y] "=&r"(y)', '[z] "=&r"(z)'] + (['[lo] "=&r"(lo)'] if n_lo else [])
    decl_lo = f"\n    {lo_type} lo;" if n_lo else ""
    if s.nx == 3:
        sx = "((int32_t)((uint32_t)x << 8) >> 8)"
    else:
        sx = "x"
    return f"""/* floor(x * k / 2^{8 * s.sb}) of the low {s.nx} byte(s) of x (signed) and
 * k < 2^{8 * s.nk}, wrapped to int32 (codegen/mulstage.py: Shape({s.nx}, {s.nk}, {s.sb})). */
static inline __attribute__((always_inline)) int32_t {s.name}({s.x_type} x, {s.k_type} k)
{{
#if defined(__AVR__)
    int32_t y;
    uint8_t z;{decl_lo}
    __asm__(
{body}
        : {", ".join(outs)}
        : [x] "r"(x), [k] "r"(k));
    return y;
#else
    return (int32_t)(uint32_t)(uint64_t)(((int64_t){sx} * (int64_t)k) >> {8 * s.sb});
#endif
}}
"""


def c_functions(shapes) -> str:
    """C definitions of every distinct shape, sorted (deterministic output)."""
    return "\n".join(c_function(s) for s in sorted(set(shapes)))


def edge_vectors(s: Shape | None) -> tuple[list[int], list[int]]:
    """Edge values (xs, ks) for shape ``s`` (None: ``fx_mulhi_s32_u16``), used pairwise.

    x: 0, ±1, the ends of the signed nx-byte range and one beyond, byte boundaries,
    int32 extremes (the routine reads only the low nx bytes); k: 0, 1, 2^(8nk-1),
    2^(8nk) - 1.
    """
    nx, nk = (4, 2) if s is None else (s.nx, s.nk)
    hi = (1 << (8 * nx - 1)) - 1
    xs = [0, 1, -1, hi, -hi - 1, hi - 1, -hi, 0x7F, 0x80, 0xFF, 0x100, -0x80, -0x81, -0x100,
          0x7FFF, -0x8000, 0x7FFFFF, -0x800000, (1 << 31) - 1, -(1 << 31), hi + 1, -hi - 2]
    ks = [0, 1, 1 << (8 * nk - 1), (1 << (8 * nk)) - 1]
    return [wrap(x, 32) for x in xs], ks


def _xorshift32(state: int, count: int) -> tuple[list[int], int]:
    out = []
    for _ in range(count):
        state ^= (state << 13) & 0xFFFFFFFF
        state ^= state >> 17
        state ^= (state << 5) & 0xFFFFFFFF
        out.append(state)
    return out, state


def random_vectors(state: int, count: int, k_mask: int) -> tuple[list[tuple[int, int]], int]:
    """The chip's xorshift32 vectors: x = (int32)r1 >> (r2 & 31), k = r3 & k_mask."""
    vec = []
    for _ in range(count):
        (a, b, c), state = _xorshift32(state, 3)
        vec.append((wrap(a, 32) >> (b & 31), c & k_mask))
    return vec, state


def reference(s: Shape | None, x: int, k: int) -> int:
    """What the C routine returns (None: ``fx_mulhi_s32_u16``)."""
    if s is None:
        return (wrap(x, 32) * k) >> 16
    return s.apply(x, k)


__all__ = ["Shape", "c_function", "c_functions", "edge_vectors", "random_vectors", "reference",
           "sext", "x_bytes_for"]
