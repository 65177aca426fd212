"""The seed's tuning procedure, run on the simulated plant, and the period-halving diagnosis.

Tuning one joint (``docs/analysis.md``): the other joints are locked (held still, as on a
bench, so the joint sees exactly the inertia M_ii the linear analysis uses), gravity
feedforward on, Ki = Kd = 0; Kp is raised in geometric steps until a small step response
oscillates without decaying; Kp is halved; Kd is raised until the step overshoot is
below a target; a small Ki is added only if a steady-state error remains. Every
simulation is :func:`armloop.host.model.closed_loop.simulate` with the model's non-idealities.

Diagnosis: the same move and hold at the configured control period and at half of it.
If the symptom improves markedly (at least halves), it is delay; if not, it is the model.

Units: SI inside (rad, N·m, s); gains as in the model file.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from armloop.host.model import analysis
from armloop.host.model.arm import ArmModel, model_from_dict
from armloop.host.model.closed_loop import make_controller, simulate, trapezoid_reference
from armloop.host.model.errors import ArmloopError
from armloop.host.model.files import write_text_atomic

STEP_DEG = 5.0
KP_FACTOR = 1.25
KD_FACTOR = 1.25
OVERSHOOT_TARGET = 0.05  # fraction of the step
SUSTAINED_RATIO = 0.99  # last-window amplitude / previous-window amplitude
NOISE_COUNTS = 4  # an oscillation must exceed this many encoder counts peak-to-peak
SSE_COUNTS = 2  # a steady-state error must exceed this many encoder counts
KI_FRACTION = 0.1  # integral corner ki/kp at this fraction of the crossover
IMPROVEMENT = 0.5  # diagnosis: "improves markedly" = the symptom at least halves
_MAX_SIM_STEP = 1e-3  # s


# ----------------------------------------------------------------------------- helpers


def with_payload(model: ArmModel, extra_kg: float) -> ArmModel:
    """The model with ``extra_kg`` more payload at the tip (a load the feedforward ignores
    when the controller keeps the original model)."""
    payload = model.tip.payload_mass + extra_kg
    if payload < 0:
        raise ArmloopError(f"payload error {extra_kg} kg leaves a negative payload")
    return replace(model, tip=replace(model.tip, payload_mass=payload))


def with_rate(model: ArmModel, rate_hz: float) -> ArmModel:
    """The model at another control rate; the computation delay keeps its fraction of the
    period (as :func:`armloop.host.model.closed_loop.simulate` does)."""
    frac = model.control.computation_delay * model.control.rate_hz
    return replace(model, control=replace(model.control, rate_hz=float(rate_hz),
                                          computation_delay=frac / rate_hz))


def simulation_step(model: ArmModel) -> float:
    """Plant step for the procedure: ≤ 1 ms, a whole fraction of both the control period
    and the computation delay (so the delay is simulated exactly), never coarser than
    needed; the model's own step if it is finer or the joints are flexible."""
    dt = model.control.dt
    if any(j.plant.stiffness > 0 for j in model.joints) or model.plant.step >= _MAX_SIM_STEP:
        return model.plant.step
    frac = model.control.computation_delay / dt
    n0 = math.ceil(dt / _MAX_SIM_STEP - 1e-9)
    for n in range(n0, n0 + 400):
        if abs(frac * n - round(frac * n)) < 1e-6:
            return dt / n
    return model.plant.step


def _round(x: float) -> float:
    return float(f"{x:.4g}")


def _joint_index(model: ArmModel, joint: int | str) -> int:
    if isinstance(joint, str):
        if joint not in model.joint_names:
            raise ArmloopError(f"no joint named {joint!r} (joints: "
                               f"{', '.join(model.joint_names)})")
        return model.joint_names.index(joint)
    if not 0 <= joint < model.n:
        raise ArmloopError(f"joint index {joint} out of range 0..{model.n - 1}")
    return joint


def _step_run(model: ArmModel, plant_model: ArmModel, joint: int, q0: np.ndarray,
              step: float, duration: float, nonideal, sim_step: float, controller: str,
              lock_others: bool):

    target = q0.copy()
    target[joint] += step
    others = tuple(i for i in range(model.n) if i != joint)
    block = (others, 0.0, duration + 1.0) if (lock_others and others) else None
    ctrl = make_controller(model, controller)
    return simulate(plant_model, target, duration, ctrl, nonideal, q0=q0, block=block,
                    step=sim_step), target


@dataclass(frozen=True)
class Oscillation:
    """Tail of a step response: peak-to-peak (rad) of the error in the last two windows,
    their ratio, and the oscillation frequency (rad/s, from zero crossings; nan if none)."""

    previous: float
    last: float
    ratio: float
    frequency: float
    sustained: bool


def measure_oscillation(t: np.ndarray, error: np.ndarray, window: float,
                        noise: float) -> Oscillation:
    """Sustained = the last window's peak-to-peak is above ``noise`` and at least
    :data:`SUSTAINED_RATIO` of the window before (not decaying)."""
    t_end = float(t[-1])
    prev = error[(t >= t_end - 2 * window) & (t < t_end - window)]
    last = error[t >= t_end - window]
    a, b = float(np.ptp(prev)), float(np.ptp(last))
    ratio = b / a if a > 0 else (math.inf if b > 0 else 0.0)
    centred = last - 0.5 * (last.max() + last.min())
    crossings = int(np.count_nonzero(np.signbit(centred[1:]) != np.signbit(centred[:-1])))
    freq = math.pi * crossings / window if crossings >= 2 else math.nan
    return Oscillation(a, b, ratio, freq, bool(b > noise and ratio >= SUSTAINED_RATIO))


# ----------------------------------------------------------------------------- tuning


@dataclass(frozen=True)
class TuneStep:
    """One simulated trial of the procedure."""

    stage: str  # "kp", "kd", "ki"
    kp: float
    ki: float
    kd: float
    note: str  # what was measured and decided, one line
    oscillating: bool = False
    overshoot: float = math.nan  # fraction of the step
    steady_state_error: float = math.nan  # rad


@dataclass(frozen=True)
class TuneResult:
    """Gains found for one joint and the trials that led there."""

    joint: str
    kp: float
    ki: float
    kd: float
    kp_oscillation: float  # first Kp that oscillated without decaying
    kp_last_stable: float  # the Kp step before it
    oscillation_frequency: float  # rad/s, measured at kp_oscillation
    predicted_critical_kp: float  # the sampled-loop gain margin of the P loop (analysis)
    predicted_frequency: float  # rad/s, its phase crossover
    steps: tuple[TuneStep, ...] = field(default=())


def tune_joint(model: ArmModel, joint: int | str, *, pose: np.ndarray | None = None,
               step_deg: float = STEP_DEG, plant_model: ArmModel | None = None,
               nonideal=None, overshoot_target: float = OVERSHOOT_TARGET,
               kp_factor: float = KP_FACTOR, kd_factor: float = KD_FACTOR,
               sim_step: float | None = None, max_trials: int = 40,
               echo=None) -> TuneResult:
    """Run the seed's procedure on joint ``joint`` (index or name) at ``pose`` (rad).

    ``plant_model``: the arm actually simulated (default ``model``); the controller's
    gravity feedforward always uses ``model`` (e.g. :func:`with_payload` for a payload
    the model does not know). ``echo``: called with each :class:`TuneStep` as it is made.
    """
    j = _joint_index(model, joint)
    n = model.n
    q0 = analysis.default_pose(model) if pose is None else np.asarray(pose, dtype=float)
    model.check_within_limits(q0, "tuning pose")
    step = math.radians(step_deg)
    if not 0 < abs(step) < math.radians(45):
        raise ArmloopError(f"tuning step must be between 0° and 45°, got {step_deg}°")
    target = q0.copy()
    target[j] += step
    model.check_within_limits(target, "tuning step target")
    if kp_factor <= 1 or kd_factor <= 1:
        raise ArmloopError("the geometric factors must be > 1")
    plant_model = model if plant_model is None else plant_model
    h = simulation_step(model) if sim_step is None else sim_step
    jt = model.joints[j]
    counts = jt.encoder.resolution
    inertia = analysis.linear_plant(model, j, q0, "full").inertia
    steps: list[TuneStep] = []

    def record(s: TuneStep) -> None:
        steps.append(s)
        if echo is not None:
            echo(s)
        if len(steps) > max_trials:
            raise ArmloopError(f"tuning joint '{jt.name}' did not converge in {max_trials} "
                               "trials")

    def trial(kp: float, ki: float, kd: float, duration: float, controller: str):
        m = model.with_gains(j, kp=kp, ki=ki, kd=kd)
        return _step_run(m, plant_model, j, q0, step, duration, nonideal, h, controller,
                         lock_others=n > 1)

    def window(kp: float) -> float:
        # at least two periods of the P loop's natural frequency, at least 0.5 s
        return max(0.5, 2 * 2 * math.pi / math.sqrt(kp / inertia))

    # 1. Kp up until sustained oscillation (Ki = Kd = 0, gravity feedforward)
    kp = _round(inertia * (2 * math.pi * 1.0) ** 2)
    last_stable = math.nan
    osc: Oscillation | None = None
    while True:
        w = window(kp)
        res, _ = trial(kp, 0.0, 0.0, 1.0 + 2 * w, "pd+gravity")
        o = measure_oscillation(res.t, res.q[:, j] - target[j], w, NOISE_COUNTS * counts)
        verdict = "sustained oscillation" if o.sustained else "decays"
        record(TuneStep("kp", kp, 0.0, 0.0,
                        f"tail peak-to-peak {math.degrees(o.previous):.3f}° → "
                        f"{math.degrees(o.last):.3f}° (×{o.ratio:.3f}): {verdict}",
                        oscillating=o.sustained))
        if o.sustained:
            osc = o
            break
        last_stable = kp
        kp = _round(kp * kp_factor)
        if kp > 1e3 * jt.drive.torque_limit / abs(step):
            raise ArmloopError(f"joint '{jt.name}': no sustained oscillation up to Kp = {kp:g}")
    if math.isnan(last_stable):
        raise ArmloopError(
            f"joint '{jt.name}' oscillates already at Kp = {kp:g} N·m/rad: it has too little "
            "damping of its own (viscous friction) for the procedure to find a stable Kp")
    kp_osc = kp
    kp = _round(kp_osc / 2.0)

    # 2. Kd up until the overshoot is below target
    # start at a damping ratio of about 0.2 by the seed's formula
    kd = _round(max(0.2 * 2 * math.sqrt(kp * inertia) - jt.drive.viscous,
                    0.05 * 2 * math.sqrt(kp * inertia)))
    best: tuple[float, float] | None = None  # (overshoot, kd)
    while True:
        w = window(kp)
        res, _ = trial(kp, 0.0, kd, 1.0 + 2 * w, "pd+gravity")
        over = step_overshoot(res, j, q0[j])
        o = measure_oscillation(res.t, res.q[:, j] - target[j], w, NOISE_COUNTS * counts)
        zeta = analysis.damping_ratio(kp, kd, inertia, jt.drive.viscous)
        ok = over < overshoot_target and not o.sustained
        record(TuneStep("kd", kp, 0.0, kd,
                        f"overshoot {100 * over:.2f} % (target < {100 * overshoot_target:g} %), "
                        f"ζ by formula {zeta:.2f}"
                        + (", oscillates" if o.sustained else ""),
                        oscillating=o.sustained, overshoot=over))
        if o.sustained:
            if best is None:
                raise ArmloopError(f"joint '{jt.name}': Kd = {kd:g} already oscillates")
            kd = best[1]  # too much derivative gain under delay: back off to the best one
            break
        if best is None or over < best[0]:
            best = (over, kd)
        if ok:
            break
        kd = _round(kd * kd_factor)

    # 3. Ki only if a steady-state error remains
    ki = 0.0
    duration = 1.0 + 2 * window(kp) + 1.0
    res, _ = trial(kp, 0.0, kd, duration, "pd+gravity")
    sse = _steady_state_error(res, j, target[j])
    tol = SSE_COUNTS * counts
    if abs(sse) <= tol:
        record(TuneStep("ki", kp, 0.0, kd,
                        f"steady-state error {math.degrees(sse):.4f}° ≤ {SSE_COUNTS} counts "
                        f"({math.degrees(tol):.4f}°): Ki stays 0", steady_state_error=sse))
    else:
        wc = analysis.continuous_margins(analysis.LinearPlant(inertia, jt.drive.viscous),
                                         analysis.LoopGains(kp, 0.0, kd)).crossover
        ki = _round(KI_FRACTION * wc * kp)
        record(TuneStep("ki", kp, 0.0, kd,
                        f"steady-state error {math.degrees(sse):.4f}° > {SSE_COUNTS} counts: "
                        f"add Ki = kp·ωc/10 = {ki:g} (ωc {wc:.2f} rad/s)",
                        steady_state_error=sse))
        long = duration + 10.0 / (KI_FRACTION * wc)
        for _ in range(4):
            res, _ = trial(kp, ki, kd, long, "pid+gravity")
            sse_i = _steady_state_error(res, j, target[j])
            over = step_overshoot(res, j, q0[j])
            too_lively = over >= 2 * overshoot_target
            good = abs(sse_i) <= tol and not too_lively
            action = ("" if good else ": halve Ki (too lively)" if too_lively
                      else ": double Ki (error remains)")
            record(TuneStep("ki", kp, ki, kd,
                            f"with Ki {ki:g}: steady-state error {math.degrees(sse_i):.4f}°, "
                            f"overshoot {100 * over:.2f} %" + action,
                            overshoot=over, steady_state_error=sse_i))
            if good:
                break
            ki = _round(ki * (0.5 if too_lively else 2.0))

    pred_kp, pred_w = analysis.critical_gain(
        analysis.linear_plant(model, j, q0, "full", gravity_stiffness=True),
        model.control.dt, model.control.computation_delay / model.control.dt)
    return TuneResult(jt.name, kp, ki, kd, kp_osc, last_stable, osc.frequency, pred_kp, pred_w,
                      tuple(steps))


def step_overshoot(res, j: int, q_start: float, tail: float = 0.25) -> float:
    """Overshoot of joint ``j``'s step response as a fraction of its travel, measured
    against where it settled (the mean over the last ``tail`` s), not the target, so a
    sag under an unmodelled load does not hide it. 0 if it barely moved."""
    sel = res.t >= res.t[-1] - tail
    final = float(np.mean(res.q[sel, j]))
    travel = final - q_start
    if abs(travel) < 1e-9:
        return 0.0
    return max(0.0, float(np.max(np.sign(travel) * (res.q[:, j] - final)))) / abs(travel)


def _steady_state_error(res, j: int, target: float, tail: float = 0.25) -> float:
    """Mean of target − q over the last ``tail`` s (rad)."""
    sel = res.t >= res.t[-1] - tail
    return float(np.mean(target - res.q[sel, j]))


# ----------------------------------------------------------------------------- writing TOML

_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\"' -]+?)\s*(\]\]?)\s*(#.*)?$")
_KEY = re.compile(r"^(\s*)(kp|ki|kd)(\s*=\s*)([^#\s][^#]*?)(\s*)(#.*)?$")


def replace_gains_text(text: str, joint: int, gains: dict[str, float],
                       source: str = "<text>") -> str:
    """The TOML ``text`` with ``kp``/``ki``/``kd`` of the ``joint``-th ``[[joint]]``'s
    ``[joint.gains]`` table replaced (comments and layout kept; a missing key is added at
    the end of that table). The result is parsed back and checked."""
    lines = text.splitlines(keepends=True)
    index = -1
    start = end = None
    in_gains = False
    for ln, line in enumerate(lines):
        m = _HEADER.match(line)
        if m:
            name = m.group(2).replace(" ", "")
            if m.group(1) == "[[" and name == "joint":
                index += 1
            if in_gains:
                end = ln
                in_gains = False
            if m.group(1) == "[" and name == "joint.gains" and index == joint:
                start, in_gains = ln, True
    if in_gains:
        end = len(lines)
    if start is None:
        raise ArmloopError(f"{source}: joint {joint + 1} has no [joint.gains] table to rewrite")
    seen = set()
    for ln in range(start + 1, end):
        m = _KEY.match(lines[ln].rstrip("\r\n"))
        if m and m.group(2) in gains:
            key = m.group(2)
            nl = lines[ln][len(lines[ln].rstrip("\r\n")):]
            comment = f"{m.group(5) or ' '}{m.group(6)}" if m.group(6) else ""
            lines[ln] = f"{m.group(1)}{key}{m.group(3)}{_toml_float(gains[key])}{comment}{nl}"
            seen.add(key)
    missing = [k for k in ("kp", "ki", "kd") if k in gains and k not in seen]
    if missing:
        at = end
        while at > start + 1 and not lines[at - 1].strip():
            at -= 1
        if at > 0 and not lines[at - 1].endswith("\n"):
            lines[at - 1] += "\n"
        lines[at:at] = [f"{k} = {_toml_float(gains[k])}\n" for k in missing]
    out = "".join(lines)
    try:
        data = tomllib.loads(out)
    except tomllib.TOMLDecodeError as exc:  # pragma: no cover - defensive
        raise ArmloopError(f"{source}: rewriting the gains broke the file: {exc}") from None
    got = data["joint"][joint]["gains"]
    for k, v in gains.items():
        if abs(float(got[k]) - v) > 1e-12 * max(1.0, abs(v)):
            raise ArmloopError(f"{source}: could not rewrite joint {joint + 1} gain {k}")
    return out


def _toml_float(x: float) -> str:
    s = repr(float(x))
    return s if ("." in s or "e" in s or "inf" in s or "nan" in s) else s + ".0"


def write_tuned(model_path: str | Path, joint: int, result: TuneResult,
                out_path: str | Path) -> ArmModel:
    """Write the model file with joint ``joint``'s gains replaced by ``result``'s, atomically
    (temporary file + ``os.replace``); validated by loading it before it replaces anything.
    Returns the new model."""
    src = Path(model_path)
    text = src.read_text(encoding="utf-8")
    new = replace_gains_text(text, joint, {"kp": result.kp, "ki": result.ki, "kd": result.kd},
                             str(src))
    out = Path(out_path)
    model = model_from_dict(tomllib.loads(new), str(out))
    original = model_from_dict(tomllib.loads(text), str(out))
    expect = original.with_gains(joint, kp=result.kp, ki=result.ki, kd=result.kd)
    if expect.canonical() != model.canonical():
        raise ArmloopError(f"{out}: the rewritten file changed more than the gains")
    write_text_atomic(out, new)
    return model


# ----------------------------------------------------------------------------- diagnosis

SYMPTOMS = ("residual_vibration", "steady_state_error", "peak_tracking_error")


@dataclass(frozen=True)
class JointSymptoms:
    """What one joint did in the move/hold at one control rate (rad)."""

    residual_vibration: float
    steady_state_error: float  # |mean error| over the end of the hold
    peak_tracking_error: float

    def get(self, name: str) -> float:
        return float(getattr(self, name))


@dataclass(frozen=True)
class JointDiagnosis:
    joint: str
    configured: JointSymptoms  # at the configured period T
    halved: JointSymptoms  # at T/2
    noise: float  # rad, below which nothing counts as a symptom
    symptom: str | None  # the dominant symptom at T (None: no symptom)
    ratio: float  # halved / configured of that symptom
    verdict: str  # "delay", "model" or "none"


@dataclass(frozen=True)
class Diagnosis:
    rate_hz: float
    joints: tuple[JointDiagnosis, ...]
    verdict: str  # of the joint with the largest symptom
    worst_joint: str | None

    def explain(self) -> str:
        if self.worst_joint is None:
            return ("no symptom above the encoder's resolution at either period: nothing to "
                    "diagnose")
        jd = next(j for j in self.joints if j.joint == self.worst_joint)
        a, b = jd.configured.get(jd.symptom), jd.halved.get(jd.symptom)
        what = jd.symptom.replace("_", " ")
        change = (f"{what} of joint '{jd.joint}' {math.degrees(a):.4f}° at {self.rate_hz:g} Hz"
                  f" → {math.degrees(b):.4f}° at {2 * self.rate_hz:g} Hz (×{jd.ratio:.2f})")
        if self.verdict == "delay":
            return (f"{change}: halving the period fixes it, so it is DELAY — raise the "
                    "control rate or cut the computation delay before touching the gains")
        return (f"{change}: halving the period does not fix it, so it is the MODEL — friction, "
                "backlash, flexibility or a wrong mass; fix the model or the mechanics before "
                "touching the gains")


def _symptoms(res, j: int, hold: float) -> JointSymptoms:
    m = res.metrics()[j]
    tail = res.t >= res.t[-1] - min(0.25, hold / 2)
    sse = abs(float(np.mean(res.target[j] - res.q[tail, j])))
    return JointSymptoms(m.residual_vibration, sse, m.peak_error)


def diagnose(model: ArmModel, joint: int | str | None = None, *, move_deg: float = 20.0,
             hold: float = 1.5, pose: np.ndarray | None = None,
             controller: str = "pid+computed-torque", nonideal=None,
             plant_model: ArmModel | None = None, sim_step: float | None = None,
             joints: Sequence[int] | None = None) -> Diagnosis:
    """The seed's experiment: one trapezoidal move of ``joint`` (default the first) by
    ``move_deg`` from ``pose``, then ``hold`` s at rest, at the configured period and at half
    of it. Per joint, the dominant symptom (largest relative to the noise floor of
    :data:`SSE_COUNTS` encoder counts) is compared: ×≤ :data:`IMPROVEMENT` → "delay",
    otherwise "model"."""

    j = 0 if joint is None else _joint_index(model, joint)
    q0 = analysis.default_pose(model) if pose is None else np.asarray(pose, dtype=float)
    model.check_within_limits(q0, "diagnosis pose")
    q1 = q0.copy()
    q1[j] += math.radians(move_deg)
    model.check_within_limits(q1, "diagnosis move")
    if hold <= 0:
        raise ArmloopError(f"hold must be > 0 s, got {hold}")
    plant_model = model if plant_model is None else plant_model
    ref = trapezoid_reference(model, q0, q1)
    duration = ref.duration + hold
    rate = model.control.rate_hz
    runs = []
    for r in (rate, 2.0 * rate):
        m = with_rate(model, r)
        pm = with_rate(plant_model, r)
        h = simulation_step(m) if sim_step is None else sim_step
        res = simulate(pm, ref, duration, make_controller(m, controller), nonideal, q0=q0,
                       step=h)
        runs.append(res)
    out = []
    idx = range(model.n) if joints is None else joints
    for i in idx:
        jt = model.joints[i]
        noise = SSE_COUNTS * jt.encoder.resolution
        a, b = _symptoms(runs[0], i, hold), _symptoms(runs[1], i, hold)
        present = [(a.get(s) / noise, s) for s in SYMPTOMS if a.get(s) > noise]
        if not present:
            out.append(JointDiagnosis(jt.name, a, b, noise, None, math.nan, "none"))
            continue
        _, name = max(present)
        ratio = b.get(name) / a.get(name)
        verdict = "delay" if ratio <= IMPROVEMENT else "model"
        out.append(JointDiagnosis(jt.name, a, b, noise, name, ratio, verdict))
    worst = max((jd for jd in out if jd.symptom),
                key=lambda jd: jd.configured.get(jd.symptom) / jd.noise, default=None)
    return Diagnosis(rate, tuple(out), worst.verdict if worst else "none",
                     worst.joint if worst else None)
