"""The closed loop: a controller sampled at its own rate driving the simulated arm.

Timing (``docs/simulation.md``): at every tick t_k = k·T (T = 1/rate) the encoders are
sampled and the controller computes τ_k from that sample and the reference at t_k;
τ_k is applied from t_k + delay until t_{k+1} + delay (zero-order hold); before the
first output arrives the drives deliver zero. The plant integrates in between at its
own internal step (:mod:`armloop.host.model.plant`).

A controller is anything with the :class:`Controller` call signature. The built-in
ones, by name (:data:`CONTROLLERS`), are the model's PID (:class:`armloop.host.model.control.PID`)
with P/PD zeroing ki/kd, plus gravity g(q_des) or computed-torque feedforward.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from armloop.host.model import dynamics
from armloop.host.model.arm import ArmModel
from armloop.host.model.control import PID
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import atomic_path
from armloop.host.model.plant import NONIDEALITIES, ArmPlant, parse_nonideal
from armloop.host.model.trajectory.pieces import FloatPiece, PiecewisePolynomial
from armloop.host.model.trajectory.sync import plan_for_model

CONTROLLERS = ("p", "pd", "pid", "pd+gravity", "pid+gravity", "pd+computed-torque",
               "pid+computed-torque")


class Controller(Protocol):
    """One control tick: time (s), desired q (rad), measured q (rad), desired q̇ (rad/s) and
    q̈ (rad/s²), all shape (n,) → the commanded joint torque (N·m), shape (n,)."""

    def __call__(self, t: float, target: np.ndarray, measured: np.ndarray,
                 qd_des: np.ndarray, qdd_des: np.ndarray) -> np.ndarray: ...


class FeedbackController:
    """PID feedback (any object with ``step(target, measured, feedforward=...)``) plus a
    feedforward: "none", "gravity" (g(q_des)) or "computed-torque" (armloop.host.model.dynamics'
    computed_torque(q_des, q̇_des, q̈_des) in the controller's ``form``, plus kd·q̇_des)."""

    def __init__(self, model: ArmModel, pid: Any, feedforward: str = "none",
                 form: str = "full") -> None:
        if feedforward not in ("none", "gravity", "computed-torque"):
            raise ArmloopError(f"unknown feedforward {feedforward!r}")
        self.model, self.pid, self.feedforward, self.form = model, pid, feedforward, form
        self._table: dict[int, np.ndarray] = {}
        self._dt = model.control.dt

    def prepare(self, t: np.ndarray, q_des: np.ndarray, qd_des: np.ndarray,
                qdd_des: np.ndarray) -> None:
        """Precompute the feedforward for the ticks ``t`` (one batched dynamics call)."""
        if self.feedforward == "none":
            return
        ff = self._ff(q_des, qd_des, qdd_des)
        self._table = {int(round(tk / self._dt)): row for tk, row in zip(t, ff, strict=True)}

    def _ff(self, q, qd, qdd) -> np.ndarray:
        if self.feedforward == "gravity":
            return dynamics.gravity_torque(self.model, q)
        form = "full" if self.form == "full" else "simplified"
        # The PID differentiates the measurement (no kick on steps), so on a moving
        # reference its D term would brake the motion itself; feeding kd·q̇_des forward
        # turns it into kd·(q̇_des − q̇), damping only the tracking error.
        kd = np.asarray(getattr(self.pid, "kd", 0.0), dtype=float)
        return dynamics.computed_torque(self.model, q, qd, qdd, form=form) + kd * qd

    def __call__(self, t, target, measured, qd_des, qdd_des) -> np.ndarray:
        ff = 0.0
        if self.feedforward != "none":
            ff = self._table.get(int(round(t / self._dt)))
            if ff is None:
                ff = self._ff(target, qd_des, qdd_des)
        return self.pid.step(target, measured, feedforward=ff)


def make_controller(model: ArmModel, name: str, form: str = "full") -> FeedbackController:
    """A built-in controller by name (:data:`CONTROLLERS`), from the model's gains."""
    if name not in CONTROLLERS:
        raise ArmloopError(f"unknown controller {name!r}; known: {', '.join(CONTROLLERS)}")
    fb, _, ff = name.partition("+")
    pid = PID.from_model(model)
    if "i" not in fb:
        pid.ki = np.zeros(pid.n)
    if "d" not in fb:
        pid.kd = np.zeros(pid.n)
    return FeedbackController(model, pid, ff or "none", form)


def as_controller(model: ArmModel, controller: str | Any, form: str = "full") -> Controller:
    """A name, an object with ``step(target, measured)`` (PID, PlainPID: feedback only),
    or a :class:`Controller` callable."""
    if isinstance(controller, str):
        return make_controller(model, controller, form)
    if hasattr(controller, "step") and not callable(controller):
        return lambda t, target, measured, qd_des, qdd_des: controller.step(target, measured)
    if callable(controller):
        return controller
    raise ArmloopError(f"not a controller: {controller!r}")


# ----------------------------------------------------------------------------- results


@dataclass(frozen=True)
class JointMetrics:
    """Per-joint figures of merit (rad, s, N·m); definitions in docs/simulation.md."""

    peak_error: float  # max |q_des − q| over the run
    overshoot: float  # past the final target in the direction of motion (≥ 0)
    settling_time: float  # from t = 0 until |q − target| stays within the band (inf: never)
    steady_state_error: float  # target − q at the end
    peak_torque: float  # max |applied torque|
    residual_vibration: float  # peak-to-peak of q over the second half of the rest period
    band: float  # the settling band used


@dataclass
class SimResult:
    """A closed-loop run. Fine-step arrays (after every internal step, index 0 = t 0):
    ``t`` (s), ``q``/``qd`` (true link angle/velocity), ``q_meas`` (the sample the
    controller last saw), ``q_des``, ``tau`` (torque applied). Tick arrays: ``tick_t``,
    ``tick_meas`` (each sample), ``tick_tau`` (each command, before the plant's limits)."""

    model: ArmModel
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_meas: np.ndarray
    q_des: np.ndarray
    tau: np.ndarray
    tick_t: np.ndarray
    tick_meas: np.ndarray
    tick_tau: np.ndarray
    q0: np.ndarray
    target: np.ndarray
    reference_end: float  # s, when the reference comes to rest (0 for a step)
    enabled: frozenset[str]
    controller: str
    band: np.ndarray

    def metrics(self) -> list[JointMetrics]:
        out = []
        t_end = float(self.t[-1])
        rest = self.t >= self.reference_end
        tail = self.t >= self.reference_end + 0.5 * max(0.0, t_end - self.reference_end)
        for i in range(self.model.n):
            q, tgt = self.q[:, i], self.target[i]
            move = tgt - self.q0[i]
            if abs(move) > 1e-12:
                over = max(0.0, float(np.max(np.sign(move) * (q - tgt))))
            else:
                over = float(np.max(np.abs(q[rest] - tgt))) if rest.any() else 0.0
            outside = np.nonzero(np.abs(q - tgt) > self.band[i])[0]
            if outside.size == 0:
                settle = 0.0
            elif outside[-1] == q.size - 1:
                settle = math.inf
            else:
                settle = float(self.t[outside[-1] + 1])
            vib = float(np.ptp(q[tail])) if tail.any() else 0.0
            out.append(JointMetrics(
                peak_error=float(np.max(np.abs(self.q_des[:, i] - q))),
                overshoot=over,
                settling_time=settle,
                steady_state_error=float(tgt - q[-1]),
                peak_torque=float(np.max(np.abs(self.tau[:, i]))),
                residual_vibration=vib,
                band=float(self.band[i]),
            ))
        return out

    def metrics_dict(self) -> dict[str, dict[str, float | None]]:
        """{joint name: {metric: value in SI}}; an infinite settling time is None."""
        out = {}
        for name, m in zip(self.model.joint_names, self.metrics(), strict=True):
            d = {k: (None if isinstance(v, float) and math.isinf(v) else v)
                 for k, v in m.__dict__.items()}
            out[name] = d
        return out

    def to_csv(self, path: str) -> None:
        """Fine-step log as CSV: t, then per joint q, q_meas, q_des, tau (SI units)."""
        names = self.model.joint_names
        header = ["t_s"] + [f"{nm}_{k}" for nm in names
                            for k in ("q_rad", "q_meas_rad", "q_des_rad", "tau_Nm")]
        cols = [self.t]
        for i in range(self.model.n):
            cols += [self.q[:, i], self.q_meas[:, i], self.q_des[:, i], self.tau[:, i]]
        data = np.column_stack(cols)
        with atomic_path(path) as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(header)
            w.writerows([f"{x:.9g}" for x in row] for row in data)


# ----------------------------------------------------------------------------- the loop


@dataclass(frozen=True)
class Block:
    """Hold the links of ``joints`` still (an obstacle) for start <= t < end (s, ticks)."""

    joints: tuple[int, ...]
    start: float
    end: float


def _as_block(block: Any, n: int) -> Block | None:
    if block is None or isinstance(block, Block):
        return block
    try:
        joints, start, end = block
    except (TypeError, ValueError):
        raise ArmloopError("block: expected (joints, start_s, end_s)") from None
    joints = (joints,) if isinstance(joints, int) else tuple(int(j) for j in joints)
    if any(not 0 <= j < n for j in joints):
        raise ArmloopError(f"block: joint index out of range 0..{n - 1}: {joints}")
    return Block(joints, float(start), float(end))


def _reference(reference: Any, n: int) -> tuple[PiecewisePolynomial, float]:
    """A PiecewisePolynomial (or something with ``to_pieces()``) or a constant pose."""
    if hasattr(reference, "to_pieces"):
        reference = reference.to_pieces()
    if isinstance(reference, PiecewisePolynomial):
        if reference.n_joints != n:
            raise ArmloopError(f"reference has {reference.n_joints} joints, the arm {n}")
        return reference, reference.duration
    target = np.asarray(reference, dtype=float)
    if target.shape != (n,) or not np.all(np.isfinite(target)):
        raise ArmloopError(f"reference: expected a trajectory or {n} finite joint angles")
    return PiecewisePolynomial([FloatPiece(0.0, target[:, None])]), 0.0


#: The closed loop keeps every plant step (positions, velocities, torques, measurements and
#: the reference, for the metrics and the CSV): about this many bytes per step, plus this
#: many per joint and step (measured: 600 bytes a step for two joints, 1,600 for six).
LOG_BYTES_PER_STEP = 200
LOG_BYTES_PER_JOINT_STEP = 250
#: A simulation that would keep more than this is refused before it starts.
LOG_MEMORY_BUDGET = 2 * 1024 ** 3


def plant_steps(duration: float, dt: float, step: float) -> int:
    """Plant steps of a ``duration`` s simulation: whole steps of about ``step`` per control
    period ``dt``, as :func:`simulate` takes them."""
    return max(1, math.ceil(duration / dt - 1e-9)) * max(1, round(dt / step)) + 1


def log_bytes(n: int, steps: int) -> int:
    """Memory a simulation of ``n`` joints and ``steps`` plant steps keeps (bytes, about)."""
    return steps * (LOG_BYTES_PER_STEP + n * LOG_BYTES_PER_JOINT_STEP)


def max_duration(n: int, dt: float, step: float) -> float:
    """The longest simulation (s) of ``n`` joints that stays within :data:`LOG_MEMORY_BUDGET`."""
    per_s = log_bytes(n, max(1, round(dt / step))) / dt
    return LOG_MEMORY_BUDGET / per_s


def memory_text(nbytes: float) -> str:
    """``nbytes`` in GB or MB, for messages."""
    gb = nbytes / 1024 ** 3
    return f"{gb:.3g} GB" if gb >= 0.1 else f"{nbytes / 1024 ** 2:.3g} MB"


def simulate(model: ArmModel, reference: Any, duration: float,
             controller: str | Any = "pid+computed-torque",
             nonideal: str | Sequence[str] | None = None,
             rate_hz: float | None = None, delay: float | None = None, q0=None,
             disturbance: Callable[[float], Any] | Any = None, block: Any = None,
             form: str = "full", controller_form: str = "full",
             step: float | None = None, band=None) -> SimResult:
    """Run the closed loop for ``duration`` s and return the log and metrics.

    ``reference``: a trajectory (desired q, q̇, q̈) or a constant target pose (a step);
    ``controller``: a name from :data:`CONTROLLERS`, a PID-like object or a
    :class:`Controller`; ``nonideal``: see :func:`armloop.host.model.plant.parse_nonideal`;
    ``rate_hz``: control rate (default the model's; the delay then keeps its fraction
    of the period unless ``delay`` (s) is given); ``q0``: start pose (default the
    reference at t = 0); ``disturbance``: external link torque, constant (n,) or a
    function of t, sampled each tick; ``block``: (joints, start, end) or :class:`Block`;
    ``form``: the plant's dynamics, ``controller_form`` the feedforward's ("full",
    "simplified"); ``step``: internal step (default ``model.plant.step``); ``band``:
    settling band per joint in rad (default one encoder count).
    """
    n = model.n
    if not (math.isfinite(duration) and duration > 0):
        raise ArmloopError(f"duration must be a positive time in s, got {duration}")
    if rate_hz is not None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ArmloopError(f"control rate must be positive, got {rate_hz}")
        frac = model.control.computation_delay * model.control.rate_hz
        model = replace(model, control=replace(
            model.control, rate_hz=float(rate_hz), computation_delay=frac / rate_hz))
    dt = model.control.dt
    delay = model.control.computation_delay if delay is None else float(delay)
    if not 0 <= delay <= dt:
        raise ArmloopError(f"delay must be between 0 and one control period ({dt} s), got {delay}")
    h = model.plant.step if step is None else float(step)
    if not (math.isfinite(h) and h > 0):
        raise ArmloopError(f"plant step must be a positive time in s, got {h}")
    need = log_bytes(n, plant_steps(duration, dt, h))
    if need > LOG_MEMORY_BUDGET:
        raise ArmloopError(
            f"a {duration:g} s simulation at {h * 1e3:g} ms plant steps of {n} joints would "
            f"keep {memory_text(need)} (at most {memory_text(LOG_MEMORY_BUDGET)}: "
            f"{max_duration(n, dt, h):.4g} s at this step)")
    per_tick = max(1, round(dt / h))
    h = dt / per_tick  # a whole number of internal steps per control period
    delay_steps = min(per_tick, round(delay / h))
    ref, ref_end = _reference(reference, n)
    q_start = ref.sample(0.0).q[0] if q0 is None else np.broadcast_to(
        np.asarray(q0, dtype=float), (n,)).copy()
    blk = _as_block(block, n)
    enabled = parse_nonideal(nonideal, model)
    plant = ArmPlant(model, enabled, form=form, step=h, q0=q_start)
    ctrl = as_controller(model, controller, controller_form)
    name = controller if isinstance(controller, str) else type(controller).__name__

    n_ticks = max(1, math.ceil(duration / dt - 1e-9))
    tick_t = np.arange(n_ticks) * dt
    rs = ref.sample(tick_t)
    if hasattr(ctrl, "prepare"):
        ctrl.prepare(tick_t, rs.q, rs.qd, rs.qdd)
    pid = getattr(ctrl, "pid", controller if hasattr(controller, "reset") else None)
    if pid is not None and hasattr(pid, "reset"):
        try:
            pid.reset(plant.measure())
        except TypeError:
            pid.reset()

    log: list = [(plant.q.tolist(), plant.qd.tolist())]
    tau_log = np.zeros((n_ticks * per_tick + 1, n))
    meas_log = np.zeros((n_ticks * per_tick + 1, n))
    tick_meas = np.zeros((n_ticks, n))
    tick_tau = np.zeros((n_ticks, n))
    applied_prev = np.zeros(n)
    no_block = [False] * n
    for k in range(n_ticks):
        t = float(tick_t[k])
        meas = plant.measure()
        cmd = np.asarray(ctrl(t, rs.q[k], meas, rs.qd[k], rs.qdd[k]), dtype=float)
        applied = plant.applied_torque(cmd)
        tick_meas[k], tick_tau[k] = meas, np.broadcast_to(cmd, (n,))
        dist = disturbance(t) if callable(disturbance) else disturbance
        blocked = no_block
        if blk is not None and blk.start <= t < blk.end:
            blocked = [i in blk.joints for i in range(n)]
        i0 = k * per_tick
        meas_log[i0 + 1:i0 + per_tick + 1] = meas
        tau_log[i0 + 1:i0 + delay_steps + 1] = applied_prev
        tau_log[i0 + delay_steps + 1:i0 + per_tick + 1] = applied
        if delay_steps:
            plant.advance(applied_prev, delay_steps, dist, blocked, log)
        if per_tick - delay_steps:
            plant.advance(applied, per_tick - delay_steps, dist, blocked, log)
        applied_prev = applied
    meas_log[0] = tick_meas[0]
    t_fine = np.arange(len(log)) * h
    q = np.array([e[0] for e in log])
    qd = np.array([e[1] for e in log])
    if not np.all(np.isfinite(q)):
        raise ArmloopError("the simulation diverged (non-finite angles): the loop is unstable "
                           "or the plant step too coarse")
    res = np.array([j.encoder.resolution for j in model.joints])
    band_arr = res if band is None else np.broadcast_to(np.asarray(band, dtype=float), (n,))
    return SimResult(
        model=model, t=t_fine, q=q, qd=qd, q_meas=meas_log, q_des=ref.sample(t_fine).q,
        tau=tau_log, tick_t=tick_t, tick_meas=tick_meas, tick_tau=tick_tau, q0=q_start,
        target=ref.sample(ref.duration).q[0], reference_end=ref_end, enabled=enabled,
        controller=name, band=np.array(band_arr, dtype=float),
    )


# ----------------------------------------------------------------------------- headline


def trapezoid_reference(model: ArmModel, q0, q1) -> PiecewisePolynomial:
    """A synchronised trapezoidal move q0 → q1 under the model's limits (the planner's)."""
    return plan_for_model(model, q0, q1, "trapezoid").to_pieces()


#: The headline moves the first joint this fraction of the way from the zero pose to its
#: farther limit (the seed arm: 90° of its 150°), the others hold 0.
HEADLINE_MOVE_FRACTION = 0.6
# Sizes used by the headline when the model leaves a non-ideality at zero (plausible for
# a small geared hobby arm): Coulomb 0.05 N·m, static 0.08 N·m, backlash 0.2°,
# joint spring 500 N·m/rad (~40 Hz) with 0.02 N·m·s/rad.
HEADLINE_SIZES = {"coulomb": 0.05, "static": 0.08, "backlash": math.radians(0.2),
                  "stiffness": 500.0, "spring_damping": 0.02}
#: A supply the model does not size: the seed article's bench supply, 3 N·m for its two
#: 8 N·m drives, as that share of the arm's summed torque limits, with 20 %/N·m sag.
HEADLINE_SUPPLY = (3.0 / 16.0, 0.2)
HEADLINE_SUPPLY_REF = 3.0  # N·m: the supply the sag above is per N·m of


@dataclass(frozen=True)
class HeadlineRow:
    label: str
    reference: str  # "step" or "trapezoid"
    nonideal: tuple[str, ...]
    metrics: tuple[JointMetrics, ...]


def headline_model(model: ArmModel) -> ArmModel:
    """The model with every zero-sized non-ideality given its :data:`HEADLINE_SIZES`, and a
    supply (:data:`HEADLINE_SUPPLY`) sized from its torque limits where it gives none."""
    joints = []
    for j in model.joints:
        p = j.plant
        changes = {k: v for k, v in HEADLINE_SIZES.items() if getattr(p, k) == 0}
        if "static" in changes and p.coulomb > changes["static"]:
            changes["static"] = p.coulomb
        joints.append(replace(j, plant=replace(p, **changes)))
    plant = model.plant
    if plant.supply_limit == 0:
        share, sag = HEADLINE_SUPPLY
        limit = share * sum(j.drive.torque_limit for j in model.joints)
        # the sag scaled with the supply: it falls to nothing at the same multiple of its
        # limit as the seed's 3 N·m at 0.2/(N·m)
        plant = replace(plant, supply_limit=limit, supply_sag=sag * HEADLINE_SUPPLY_REF / limit)
    return replace(model, joints=tuple(joints), plant=plant)


def headline_poses(m: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """The headline's move (rad): from the zero pose (clipped into the limits) the first
    joint :data:`HEADLINE_MOVE_FRACTION` of the way to its farther limit."""
    q0 = np.clip(np.zeros(m.n), m.q_min, m.q_max)
    q1 = q0.copy()
    far = m.q_max[0] if m.q_max[0] - q0[0] >= q0[0] - m.q_min[0] else m.q_min[0]
    q1[0] = q0[0] + HEADLINE_MOVE_FRACTION * (far - q0[0])
    return q0, q1


def headline_duration(model: ArmModel) -> float:
    """The headline's default simulated time (s): its move plus 1 s."""
    m = headline_model(model)
    return trapezoid_reference(m, *headline_poses(m)).duration + 1.0


def _supply_notes(m: ArmModel, q0: np.ndarray, q1: np.ndarray, demand: float) -> list[str]:
    """Why the headline leaves the supply row out, if it does: a supply that cannot carry
    the arm's static load, or one the full stack's peak demand ``demand`` (N·m, summed over
    the joints) drives past the most it delivers, ``(1 + sag·L) / (2·sag)`` (beyond it the
    supply collapses and the row would show the arm falling, not the sag)."""
    lim, sag = m.plant.supply_limit, m.plant.supply_sag
    load = max(float(np.abs(dynamics.gravity_torque(m, q)).sum()) for q in (q0, q1))
    if load >= lim:
        return [f"full stack + supply: left out: the supply ({lim:.3g} N·m) cannot "
                f"carry the arm's static load of {load:.3g} N·m"]
    if sag > 0 and demand > (1 + sag * lim) / (2 * sag):
        return [f"full stack + supply: left out: the move's peak demand ({demand:.3g} N·m) "
                f"is past the most the supply delivers ({(1 + sag * lim) / (2 * sag):.3g} N·m "
                f"for {lim:.3g} N·m with {sag:.3g}/(N·m) sag): it would collapse"]
    return []


class HeadlineRows(list):
    """The headline's rows; :attr:`notes`: the rows it left out, and why."""

    notes: list[str]


def headline_table(model: ArmModel, duration: float | None = None,
                   step: float | None = None) -> list[HeadlineRow]:
    """The headline move (:func:`headline_poses`; the seed arm: its 90° shoulder move
    (0, 0) → (90°, 0)), PID + computed-torque feedforward,
    on a plant with viscous and Coulomb friction and encoder quantisation: commanded as a
    step, as a trapezoid (the full stack), then the full stack with each remaining
    non-ideality switched on in turn. The first joint moves, the others hold 0;
    ``duration`` defaults to the move plus 1 s."""
    m = headline_model(model)
    q0, q1 = headline_poses(m)
    traj = trapezoid_reference(m, q0, q1)
    dur = traj.duration + 1.0 if duration is None else duration
    base = ("viscous", "coulomb", "quantization")
    runs = [("step", "step", base), ("full stack", "trapezoid", base)]
    for extra in NONIDEALITIES:
        if extra not in base:
            runs.append((f"full stack + {extra}", "trapezoid", base + (extra,)))
    rows = HeadlineRows()
    rows.notes = []
    for label, kind, en in runs:
        if label == "full stack + supply":
            demand = sum(x.peak_torque for x in rows[1].metrics)
            rows.notes = _supply_notes(m, q0, q1, demand)
            if rows.notes:
                continue
        ref = q1 if kind == "step" else traj
        r = simulate(m, ref, dur, "pid+computed-torque", en, q0=q0, step=step)
        rows.append(HeadlineRow(label, kind, en, tuple(r.metrics())))
    return rows
