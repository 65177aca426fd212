"""The native target for the generated control step: host builds, batch drivers, checks.

The generated sources of a model (``armloop.codegen.render``) plus ``firmware/src/trig.c`` and
the generated batch driver are compiled for the host twice: a shared library driven
through ctypes (:class:`NativeControl`) and an ASan/UBSan executable serving the same
batches over stdin (:class:`SanitizedControl`). Both return the same numpy arrays.
:func:`check_target` runs random and edge vectors (:func:`control_vectors`) through a
target and counts mismatches against the integer reference (``armloop.codegen.intref``),
per generated function.
"""

from __future__ import annotations

import ctypes
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from armloop.codegen import toolchain as tc
from armloop.codegen.intref import (
    MODE_HOLD,
    MODE_LIMP,
    MODE_TRACK,
    BatchState,
    control_enable_batch,
    control_step_batch,
    gravity_batch,
    torque_to_duty,
)
from armloop.codegen.quantize import Formats, quantize
from armloop.codegen.render import STATIC_SOURCES, render, render_native_batch
from armloop.host.model.arm import ArmModel

FUNCTIONS = ("armloop_control_step", "armloop_gravity", "armloop_torque_to_duty",
             "armloop_control_reset", "armloop_control_enable")
STEPS_PER_SEQUENCE = 4


def _ptr(a: np.ndarray, ctype) -> Any:
    return a.ctypes.data_as(ctypes.POINTER(ctype))


def _build(model: ArmModel, sanitize: bool) -> Path:
    gcc = tc.require("gcc", "install the host C compiler")
    files = render(model)
    batch = render_native_batch(model)
    flags = tc.SANITIZE_FLAGS if sanitize else tc.NATIVE_LIB_FLAGS
    name = "control-asan" if sanitize else "control-lib"
    statics = [tc.FIRMWARE_SRC / s for s in STATIC_SOURCES]
    key = tc.cache_key([name, tc.tool_identity(gcc), *flags], statics,
                       [files[k] for k in sorted(files)] + [batch])

    def build(tmp: Path) -> None:
        gen = tc.write_generated(tmp, files)
        (gen / "native_batch.c").write_text(batch)
        srcs = [gen / "armloop_control.c", gen / "native_batch.c", tc.FIRMWARE_SRC / "trig.c"]
        out = tmp / ("control_asan" if sanitize else "libarmloop_control.so")
        extra = ["-DARMLOOP_BATCH_MAIN"] if sanitize else []
        tc.run([gcc, *flags, *extra, f"-I{gen}", f"-I{tc.FIRMWARE_SRC}", *map(str, srcs),
                 "-o", str(out)])

    out, _ = tc.cached_build(name, key, build)
    return out / ("control_asan" if sanitize else "libarmloop_control.so")


@dataclass
class ControlBatch:
    """Outputs of a control batch: duty, torque, ff (rows, n) and the final states (v, 3n)."""

    duty: np.ndarray
    torque: np.ndarray
    ff: np.ndarray
    state: np.ndarray


class ControlTarget(Protocol):
    """A place the generated functions run: native library, sanitized exe, simavr, a board."""

    name: str

    def control(self, state0, q_meas, q_des, qd_des, qdd_des, mode, ff,
                steps: int) -> ControlBatch: ...

    def gravity(self, q) -> np.ndarray: ...

    def duty(self, joint, torque) -> np.ndarray: ...

    def enable(self, kind: int, q_meas, torque, ff) -> np.ndarray: ...


def _i32(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int32)


class NativeControl:
    """The generated step as a host shared library, through ctypes."""

    name = "native"

    def __init__(self, model: ArmModel) -> None:
        self.n = model.n
        self.path = _build(model, sanitize=False)
        self._lib = ctypes.CDLL(str(self.path))

    def control(self, state0, q_meas, q_des, qd_des, qdd_des, mode, ff, steps):
        n = self.n
        state0 = _i32(state0)
        v = state0.shape[0]
        rows = v * steps
        ins = [_i32(a).reshape(rows, n) for a in (q_meas, q_des, qd_des, qdd_des)]
        mode = np.ascontiguousarray(mode, dtype=np.uint8)
        ff = np.ascontiguousarray(ff, dtype=np.uint8)
        duty = np.empty((rows, n), np.int16)
        tq = np.empty((rows, n), np.int32)
        fo = np.empty((rows, n), np.int32)
        so = np.empty((v, 3 * n), np.int32)
        c32 = ctypes.c_int32
        self._lib.ab_control_batch(
            ctypes.c_uint32(v), ctypes.c_uint32(steps), _ptr(state0, c32),
            *[_ptr(a, c32) for a in ins], _ptr(mode, ctypes.c_uint8), _ptr(ff, ctypes.c_uint8),
            _ptr(duty, ctypes.c_int16), _ptr(tq, c32), _ptr(fo, c32), _ptr(so, c32))
        return ControlBatch(duty, tq, fo, so)

    def gravity(self, q):
        q = _i32(q)
        out = np.empty_like(q)
        self._lib.ab_gravity_batch(ctypes.c_uint32(q.shape[0]), _ptr(q, ctypes.c_int32),
                                   _ptr(out, ctypes.c_int32))
        return out

    def duty(self, joint, torque):
        joint = np.ascontiguousarray(joint, dtype=np.uint8)
        torque = _i32(torque)
        out = np.empty(joint.size, np.int16)
        self._lib.ab_duty_batch(ctypes.c_uint32(joint.size), _ptr(joint, ctypes.c_uint8),
                                _ptr(torque, ctypes.c_int32), _ptr(out, ctypes.c_int16))
        return out

    def enable(self, kind, q_meas, torque, ff):
        q_meas, torque, ff = _i32(q_meas), _i32(torque), _i32(ff)
        out = np.empty((q_meas.shape[0], 3 * self.n), np.int32)
        c32 = ctypes.c_int32
        self._lib.ab_enable_batch(ctypes.c_uint32(q_meas.shape[0]), ctypes.c_uint8(kind),
                                  _ptr(q_meas, c32), _ptr(torque, c32), _ptr(ff, c32),
                                  _ptr(out, c32))
        return out


class SanitizedControl:
    """The same batches through the ASan/UBSan executable (one subprocess per call)."""

    name = "native-sanitized"

    def __init__(self, model: ArmModel) -> None:
        self.n = model.n
        self.path = _build(model, sanitize=True)

    def _call(self, req: bytes) -> bytes:
        proc = subprocess.run([str(self.path)], input=req, capture_output=True, timeout=300)
        if proc.returncode != 0 or proc.stderr:
            raise RuntimeError(f"sanitized run failed ({proc.returncode}):\n"
                               f"{proc.stderr.decode(errors='replace')}")
        return proc.stdout

    @staticmethod
    def _hdr(kind: int, v: int, steps: int) -> bytes:
        return np.array([kind, v, steps], dtype="<u4").tobytes()

    def control(self, state0, q_meas, q_des, qd_des, qdd_des, mode, ff, steps):
        n = self.n
        state0 = np.asarray(state0, dtype="<i4")
        v = state0.shape[0]
        rows = v * steps
        req = self._hdr(1, v, steps) + state0.tobytes()
        for a in (q_meas, q_des, qd_des, qdd_des):
            req += np.asarray(a, dtype="<i4").tobytes()
        req += np.asarray(mode, dtype="u1").tobytes() + np.asarray(ff, dtype="u1").tobytes()
        out = self._call(req)
        k = rows * n
        duty = np.frombuffer(out, "<i2", k).reshape(rows, n)
        tq = np.frombuffer(out, "<i4", k, 2 * k).reshape(rows, n)
        fo = np.frombuffer(out, "<i4", k, 6 * k).reshape(rows, n)
        so = np.frombuffer(out, "<i4", v * 3 * n, 10 * k).reshape(v, 3 * n)
        return ControlBatch(duty, tq, fo, so)

    def gravity(self, q):
        q = np.asarray(q, dtype="<i4")
        out = self._call(self._hdr(2, q.shape[0], 1) + q.tobytes())
        return np.frombuffer(out, "<i4").reshape(q.shape)

    def duty(self, joint, torque):
        joint = np.asarray(joint, dtype="u1")
        out = self._call(self._hdr(3, joint.size, 1) + joint.tobytes()
                         + np.asarray(torque, dtype="<i4").tobytes())
        return np.frombuffer(out, "<i2")

    def enable(self, kind, q_meas, torque, ff):
        q_meas = np.asarray(q_meas, dtype="<i4")
        req = self._hdr(5 if kind else 4, q_meas.shape[0], 1) + q_meas.tobytes()
        req += np.asarray(torque, dtype="<i4").tobytes() + np.asarray(ff, dtype="<i4").tobytes()
        return np.frombuffer(self._call(req), "<i4").reshape(q_meas.shape[0], 3 * self.n)


# ----------------------------------------------------------------------------- vectors


@dataclass
class ControlVectors:
    """Sequences of ticks: state0 (v, 3n); per tick rows (v*steps, n) and (v*steps,)."""

    steps: int
    state0: np.ndarray
    q_meas: np.ndarray
    q_des: np.ndarray
    qd_des: np.ndarray
    qdd_des: np.ndarray
    mode: np.ndarray
    ff: np.ndarray

    @property
    def calls(self) -> int:
        return self.mode.size


def _joint_arrays(f: Formats):
    def arr(attr):
        return np.array([getattr(j, attr) for j in f.joints], dtype=np.int64)

    cpr = np.array([j.counts_per_rad for j in f.joints])
    return arr("e_max"), arr("dy_max"), arr("qd_max"), arr("qdd_max"), arr("i_limit"), cpr


def control_vectors(model: ArmModel, sequences: int, seed: int = 1,
                    steps: int = STEPS_PER_SEQUENCE) -> ControlVectors:
    """Random and edge vectors for the control step.

    A quarter are edge cases: errors at and beyond the clamp both ways and around zero
    (sign changes), measurements at the joint limits and at int32/int24 extremes (wrap),
    desired poses around half a turn (angle wrap), velocities and accelerations beyond
    their clamps, integral at ±i_limit; the rest are random within (and a little beyond)
    the model's ranges, with random modes and feedforward flags.
    """
    f = quantize(model)
    rng = np.random.default_rng(seed)
    n = f.n
    e_max, dy_max, qd_max, qdd_max, i_lim, cpr = _joint_arrays(f)
    rows = sequences * steps
    lo = np.floor(model.q_min * cpr).astype(np.int64)
    hi = np.ceil(model.q_max * cpr).astype(np.int64)
    span = hi - lo
    q_meas = rng.integers(lo - span // 4, hi + span // 4, size=(rows, n))
    # walk within a sequence so the derivative sees small and large changes
    q_meas = q_meas.reshape(sequences, steps, n)
    walk = rng.integers(-3 * dy_max, 3 * dy_max + 1, size=(sequences, steps, n))
    q_meas = (q_meas[:, :1, :] + np.cumsum(walk, axis=1)).reshape(rows, n)
    err = rng.integers(-e_max - e_max // 4, e_max + e_max // 4 + 1, size=(rows, n))
    small = rng.random((rows, n)) < 0.3
    err = np.where(small, rng.integers(-2000, 2001, size=(rows, n)), err)
    q_des = q_meas * 256 + err
    qd = rng.integers(-qd_max - qd_max // 4, qd_max + qd_max // 4 + 1, size=(rows, n))
    qdd = rng.integers(-qdd_max - qdd_max // 4, qdd_max + qdd_max // 4 + 1, size=(rows, n))
    mode = rng.choice([MODE_LIMP, MODE_HOLD, MODE_TRACK, MODE_TRACK, MODE_TRACK], size=rows)
    ff = rng.integers(0, 4, size=rows)
    d_max = dy_max * 256
    integral = rng.integers(-i_lim, i_lim + 1, size=(sequences, n))
    deriv = rng.integers(-d_max, d_max + 1, size=(sequences, n))
    prev = q_meas.reshape(sequences, steps, n)[:, 0, :] + rng.integers(
        -2 * dy_max, 2 * dy_max + 1, size=(sequences, n))

    # edge cases in the first quarter of the sequences
    m = sequences // 4
    if m:
        er = m * steps
        kinds = rng.integers(0, 8, size=(er, n))
        sgn = rng.choice([-1, 1], size=(er, n))
        qm = q_meas[:er]
        edge_err = np.select(
            [kinds == 0, kinds == 1, kinds == 2, kinds == 3],
            [sgn * e_max, sgn * (e_max + 1), sgn * rng.integers(0, 3, size=(er, n)),
             sgn * (2**31 - 1 - np.abs(qm) * 256) // 2],
            default=err[:er])
        qm = np.select([kinds == 4, kinds == 5],
                       [np.where(sgn > 0, hi, lo), sgn * (2**23 + rng.integers(-4, 5, (er, n)))],
                       default=qm)
        q_meas[:er] = qm
        q_des[:er] = np.clip(qm * 256 + edge_err, -2**31, 2**31 - 1)
        half = np.array([1 << (j.bits + 7) for j in f.joints], dtype=np.int64)  # half turn Q8
        wrap_pose = kinds == 6
        q_des[:er] = np.where(wrap_pose, sgn * half + rng.integers(-300, 301, (er, n)),
                              q_des[:er])
        qd[:er] = np.where(kinds == 7, sgn * (qd_max + rng.integers(0, 3, (er, n))), qd[:er])
        qdd[:er] = np.where(kinds == 7, -sgn * (qdd_max + rng.integers(0, 3, (er, n))),
                            qdd[:er])
        integral[:m] = np.where(rng.random((m, n)) < 0.5, rng.choice([-1, 1], (m, n)) * i_lim,
                                integral[:m])
        mode[:er] = np.where(rng.random(er) < 0.8, MODE_TRACK, mode[:er])
        ff[:er] = np.where(rng.random(er) < 0.5, 3, ff[:er])
    state0 = np.concatenate([integral, deriv, prev], axis=1)
    i32 = (-2**31, 2**31 - 1)
    return ControlVectors(steps, state0.astype(np.int64), np.clip(q_meas, *i32),
                          np.clip(q_des, *i32), qd, qdd, mode, ff)


def reference_control(f: Formats, vec: ControlVectors) -> ControlBatch:
    """The integer reference's outputs for ``vec`` (vectorised)."""
    n, steps = f.n, vec.steps
    v = vec.state0.shape[0]
    s = BatchState(vec.state0[:, :n].copy(), vec.state0[:, n:2 * n].copy(),
                   vec.state0[:, 2 * n:].copy())
    rows = v * steps
    duty = np.empty((rows, n), np.int64)
    tq = np.empty((rows, n), np.int64)
    fo = np.empty((rows, n), np.int64)
    for k in range(steps):
        r = np.arange(v) * steps + k
        d, t, o = control_step_batch(f, s, vec.q_meas[r], vec.q_des[r], vec.qd_des[r],
                                     vec.qdd_des[r], vec.mode[r], vec.ff[r])
        duty[r], tq[r], fo[r] = d, t, o
    return ControlBatch(duty, tq, fo, np.concatenate([s.integral, s.deriv, s.prev], axis=1))


def check_target(target: ControlTarget, model: ArmModel, vectors: int = 100_000,
                 seed: int = 1) -> dict[str, dict[str, int]]:
    """Run ``vectors`` calls of each generated function on ``target``; mismatches per function.

    A control-step vector is one call (a tick within a sequence of
    :data:`STEPS_PER_SEQUENCE`); it mismatches if any output or, at the end of its
    sequence, any state word differs from the integer reference.
    """
    f = quantize(model)
    n = f.n
    rng = np.random.default_rng(seed + 7)
    seqs = max(1, -(-vectors // STEPS_PER_SEQUENCE))
    vec = control_vectors(model, seqs, seed)
    got = target.control(vec.state0, vec.q_meas, vec.q_des, vec.qd_des, vec.qdd_des, vec.mode,
                         vec.ff, vec.steps)
    ref = reference_control(f, vec)
    row_bad = ((got.duty != ref.duty) | (got.torque != ref.torque) | (got.ff != ref.ff)).any(1)
    seq_bad = (got.state != ref.state).any(1)
    row_bad.reshape(seqs, vec.steps)[:, -1] |= seq_bad
    result = {"armloop_control_step": {"vectors": int(vec.calls),
                                       "mismatches": int(row_bad.sum())}}

    # gravity: poses anywhere in int32 range bands, around half turns and joint limits
    nv = max(1, vectors)
    cpr = np.array([j.counts_per_rad for j in f.joints])
    q = np.round(rng.uniform(model.q_min - 1, model.q_max + 1, (nv, n)) * cpr * 256)
    wide = rng.random((nv, n)) < 0.1
    q = np.where(wide, rng.integers(-2**31, 2**31, (nv, n)), q).astype(np.int64)
    g_got = target.gravity(q)
    g_ref = gravity_batch(f, q)
    result["armloop_gravity"] = {"vectors": nv,
                                 "mismatches": int((g_got != g_ref).any(1).sum())}

    joint = rng.integers(0, n + 1, nv)  # n: an out-of-range joint returns 0
    lim = np.array([j.torque_limit for j in f.joints] + [1 << 20])[joint]
    torque = rng.integers(-lim - lim // 8, lim + lim // 8 + 1)
    edge = rng.random(nv) < 0.1
    torque = np.where(edge, rng.integers(-2**31, 2**31, nv), torque)
    d_got = target.duty(joint, torque)
    d_ref = np.array([torque_to_duty(f, int(j), int(t)) for j, t in zip(joint, torque,
                                                                        strict=True)])
    result["armloop_torque_to_duty"] = {"vectors": nv, "mismatches": int((d_got != d_ref).sum())}

    qm = rng.integers(-2**31, 2**31, (nv, n))
    tl = np.array([j.torque_limit for j in f.joints])
    tq = rng.integers(-tl, tl + 1, (nv, n))
    ffv = rng.integers(-tl, tl + 1, (nv, n))
    zeros = np.zeros((nv, n), np.int64)
    en = control_enable_batch(f, qm, tq, ffv)
    refs = {0: np.concatenate([zeros, zeros, qm], axis=1),
            1: np.concatenate([en.integral, en.deriv, en.prev], axis=1)}
    for kind, name in ((0, "armloop_control_reset"), (1, "armloop_control_enable")):
        s_got = target.enable(kind, qm, tq, ffv)
        result[name] = {"vectors": nv, "mismatches": int((s_got != refs[kind]).any(1).sum())}
    return result
