"""The native target: the firmware's integer code built for the host, driven in batches.

:class:`NativeLib` loads the plain shared library through ctypes; :class:`SanitizedExe`
runs the same batch entry points in the ASan/UBSan executable (a subprocess reading
requests on stdin), so a sanitizer report fails the run without touching this process.
Both expose the same methods with the same numpy results.
"""

from __future__ import annotations

import ctypes
import subprocess
from pathlib import Path

import numpy as np

from armloop.codegen.pieces_fixed import MAX_DEGREE
from armloop.codegen.toolchain import build_native_exe, build_native_lib

NDIFF = MAX_DEGREE + 1

#: Operation codes of ``fx_batch32`` / ``fx_batch64`` (firmware/test/native_api.h).
FX32_OPS = ("add_wrap32", "sub_wrap32", "shl_wrap32", "add_sat32", "rshr32", "asr32",
            "mulhi_s32_u16", "div32", "mod32", "mul16x16", "sat16", "add_wrap16")
FX64_OPS = ("add_wrap64", "sat32_of64", "asr64")


def _ptr(a: np.ndarray, ctype) -> ctypes._Pointer:
    return a.ctypes.data_as(ctypes.POINTER(ctype))


class NativeLib:
    """ctypes view of ``libarmloop_native.so`` (built and cached on first use)."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or build_native_lib()
        self._lib = ctypes.CDLL(str(self.path))

    def fx32(self, op: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a = np.ascontiguousarray(a, dtype=np.int32)
        b = np.ascontiguousarray(b, dtype=np.int32)
        out = np.empty_like(a)
        self._lib.fx_batch32(ctypes.c_int32(FX32_OPS.index(op)), _ptr(a, ctypes.c_int32),
                             _ptr(b, ctypes.c_int32), _ptr(out, ctypes.c_int32),
                             ctypes.c_uint32(a.size))
        return out

    def fx64(self, op: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a = np.ascontiguousarray(a, dtype=np.int64)
        b = np.ascontiguousarray(b, dtype=np.int64)
        out = np.empty_like(a)
        self._lib.fx_batch64(ctypes.c_int32(FX64_OPS.index(op)), _ptr(a, ctypes.c_int64),
                             _ptr(b, ctypes.c_int64), _ptr(out, ctypes.c_int64),
                             ctypes.c_uint32(a.size))
        return out

    def fd(self, diffs: np.ndarray, degree: np.ndarray, steps: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(setpoints (n, steps), D0 before each step (n, steps), final state (n, 6))."""
        diffs = np.ascontiguousarray(diffs, dtype=np.int64)
        degree = np.ascontiguousarray(degree, dtype=np.uint8)
        n = degree.size
        sp = np.empty((n, steps), dtype=np.int32)
        d0 = np.empty((n, steps), dtype=np.int64)
        fin = np.empty((n, NDIFF), dtype=np.int64)
        self._lib.fd_batch(ctypes.c_uint32(n), _ptr(diffs, ctypes.c_int64),
                           _ptr(degree, ctypes.c_uint8), ctypes.c_uint32(steps),
                           _ptr(sp, ctypes.c_int32), _ptr(d0, ctypes.c_int64),
                           _ptr(fin, ctypes.c_int64))
        return sp, d0, fin

    def horner(self, coeffs: np.ndarray, degree: np.ndarray, shift: np.ndarray, u0: np.ndarray,
               steps: int) -> np.ndarray:
        coeffs = np.ascontiguousarray(coeffs, dtype=np.int32)
        degree = np.ascontiguousarray(degree, dtype=np.uint8)
        shift = np.ascontiguousarray(shift, dtype=np.uint8)
        u0 = np.ascontiguousarray(u0, dtype=np.uint16)
        n = degree.size
        out = np.empty((n, steps), dtype=np.int32)
        self._lib.horner_batch(ctypes.c_uint32(n), _ptr(coeffs, ctypes.c_int32),
                               _ptr(degree, ctypes.c_uint8), _ptr(shift, ctypes.c_uint8),
                               _ptr(u0, ctypes.c_uint16), ctypes.c_uint32(steps),
                               _ptr(out, ctypes.c_int32))
        return out

    def trig(self, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        angle = np.ascontiguousarray(angle, dtype=np.uint16)
        s = np.empty(angle.size, dtype=np.int16)
        c = np.empty(angle.size, dtype=np.int16)
        self._lib.trig_batch(ctypes.c_uint32(angle.size), _ptr(angle, ctypes.c_uint16),
                             _ptr(s, ctypes.c_int16), _ptr(c, ctypes.c_int16))
        return s, c


class SanitizedExe:
    """The same batches through the ASan/UBSan executable; one subprocess per call."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or build_native_exe()

    def _call(self, request: bytes) -> bytes:
        proc = subprocess.run([str(self.path)], input=request, capture_output=True,
                              timeout=120)
        if proc.returncode != 0:
            raise RuntimeError(f"sanitized run failed ({proc.returncode}):\n"
                               f"{proc.stderr.decode(errors='replace')}")
        return proc.stdout

    @staticmethod
    def _u32(*values: int) -> bytes:
        return np.array(values, dtype="<u4").tobytes()

    def fx32(self, op: str, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype="<i4")
        req = self._u32(4, FX32_OPS.index(op), a.size) + a.tobytes()
        req += np.asarray(b, dtype="<i4").tobytes()
        return np.frombuffer(self._call(req), dtype="<i4")

    def fd(self, diffs: np.ndarray, degree: np.ndarray, steps: int
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n = len(degree)
        req = (self._u32(1, n, steps) + np.asarray(diffs, dtype="<i8").tobytes()
               + np.asarray(degree, dtype="u1").tobytes())
        out = self._call(req)
        k = n * steps
        sp = np.frombuffer(out, dtype="<i4", count=k).reshape(n, steps)
        d0 = np.frombuffer(out, dtype="<i8", count=k, offset=4 * k).reshape(n, steps)
        fin = np.frombuffer(out, dtype="<i8", offset=12 * k).reshape(n, NDIFF)
        return sp, d0, fin

    def horner(self, coeffs: np.ndarray, degree: np.ndarray, shift: np.ndarray, u0: np.ndarray,
               steps: int) -> np.ndarray:
        n = len(degree)
        req = (self._u32(2, n, steps) + np.asarray(coeffs, dtype="<i4").tobytes()
               + np.asarray(degree, dtype="u1").tobytes()
               + np.asarray(shift, dtype="u1").tobytes()
               + np.asarray(u0, dtype="<u2").tobytes())
        return np.frombuffer(self._call(req), dtype="<i4").reshape(n, steps)

    def trig(self, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        angle = np.asarray(angle, dtype="<u2")
        out = self._call(self._u32(3, angle.size) + angle.tobytes())
        return (np.frombuffer(out, dtype="<i2", count=angle.size),
                np.frombuffer(out, dtype="<i2", offset=2 * angle.size))
