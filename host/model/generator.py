"""Seeded random arms: any arm the format accepts, not only the examples.

:func:`random_arm_dict` draws one arm description (the dict ``armloop.host.model.arm``
loads) from a seed; the same seed gives the same arm on every machine. What it draws:

* 1 to 6 joints (or ``joints``); each link 0.05-0.4 m long (the whole reach at most
  1.0 m), 0.02-1.0 kg, its centre of mass at 30-70 % of the link, its own inertia 0 or up
  to 1.5 × that of a uniform rod; a tip mass of 0-0.5 kg;
* limits: asymmetric position limits (−170…−20° to 20…170°, 0 inside), ``v_max``
  0.3-6 rad/s, ``a_max`` 1-40 rad/s², ``j_max`` 4-40 × ``a_max``;
* a drive whose torque limit brakes the joint at ``a_max`` everywhere, gravity against
  it (1.3-2.5 × the worst case over the limits), reflected inertia 0.002-0.1 kg·m²,
  viscous friction 0-0.3 N·m·s/rad, and on about a third of the joints a DC gearmotor
  that gives 1.2 × the torque limit at ``v_max``, its back-EMF included;
* encoders: quadrature of 8-16 bits (about three joints in four; homed ``rest`` at 0°)
  or a potentiometer of 8-12 bits;
* a control rate from :data:`RATES_HZ`, 100 Hz up to ``max_rate_hz``;
* gains that the sampled-loop analysis (``armloop.host.model.analysis``, the model's
  computation delay) finds stable with at least :data:`PHASE_MARGIN_DEG` of phase margin
  and :data:`GAIN_MARGIN_DB` of gain margin at the straight pose (the largest inertia),
  a PD design at a crossover of 1/15-1/40 of the rate, with a small integral term;
  the derivative gain keeps one encoder count per tick below a quarter of the torque
  limit, so the encoder's quantisation does not chatter the drive.

No pins here: wiring an arm to a board is the board's business
(``armloop.codegen.arm_wiring``). :func:`toml_text` writes a description as TOML
(docs/arm-format.md).
"""

from __future__ import annotations

import copy
import math
import random

import numpy as np

from armloop.host.model import analysis
from armloop.host.model.arm import MAX_JOINTS, ArmModel, model_from_dict
from armloop.host.model.dynamics import gravity_torque, mass_matrix
from armloop.host.model.errors import ArmloopError

#: The control rates a generated arm runs at (Hz), the lowest first.
RATES_HZ = (100.0, 200.0, 250.0, 400.0, 500.0, 800.0, 1000.0, 2000.0)
PHASE_MARGIN_DEG = 45.0
GAIN_MARGIN_DB = 6.0
MAX_REACH_M = 1.0
#: The derivative gain's bound: one encoder count per tick gives at most this share of
#: the torque limit.
KD_COUNT_SHARE = 0.25
#: A gearmotor gives this share more than the drive's torque limit at ``v_max``.
MOTOR_MARGIN = 1.2
_POSES = 100  # random poses (besides the limits' corners) for the drives' worst case


class GeneratorError(ArmloopError):
    """A request the generator cannot meet (joints out of range, no rate fits)."""


def random_arm_dict(seed: int, joints: int | None = None,
                    max_rate_hz: float = 1000.0) -> dict:
    """The description of a random valid arm for ``seed`` (see the module docstring)."""
    if joints is not None and not 1 <= joints <= MAX_JOINTS:
        raise GeneratorError(f"joints must be 1 to {MAX_JOINTS}, got {joints}")
    rates = [r for r in RATES_HZ if r <= max_rate_hz]
    if not rates:
        raise GeneratorError(f"no control rate of {RATES_HZ[0]:g} Hz or more fits "
                             f"under {max_rate_hz:g} Hz")
    rng = random.Random(seed)
    n = joints or rng.randint(1, MAX_JOINTS)
    lengths = [rng.uniform(0.05, 0.4) for _ in range(n)]
    scale = min(1.0, MAX_REACH_M / sum(lengths))
    out = []
    for i in range(n):
        length = math.floor(lengths[i] * scale * 1e4) / 1e4  # the reach stays within
        mass = round(rng.uniform(0.02, 1.0), 4)
        rod = mass * length**2 / 12
        quad = rng.random() < 0.75
        a_max = rng.uniform(1.0, 40.0)
        joint = {
            "name": f"j{i}",
            "link": {"length": length, "mass": mass,
                     "com": round(length * rng.uniform(0.3, 0.7), 4),
                     "inertia": 0.0 if rng.random() < 0.3 else rod * rng.uniform(0.1, 1.5)},
            "limits": {"position_min_deg": round(-rng.uniform(20.0, 170.0), 2),
                       "position_max_deg": round(rng.uniform(20.0, 170.0), 2),
                       "v_max": rng.uniform(0.3, 6.0), "a_max": a_max,
                       "j_max": a_max * rng.uniform(4.0, 40.0)},
            "drive": {"inertia": rng.uniform(0.002, 0.1), "viscous": rng.uniform(0.0, 0.3),
                      "torque_limit": 1.0},  # set below from the arm's worst case
            "encoder": ({"kind": "quadrature", "bits": rng.randint(8, 16)} if quad
                        else {"kind": "potentiometer", "bits": rng.randint(8, 12)}),
            "gains": {"kp": 1.0},  # designed below
        }
        if quad:  # the user's statement that the joint powers up at rest at 0°
            joint["homing"] = {"method": "rest"}
        out.append(joint)
    data = {"name": f"generated-{seed}",
            "tip": {"gripper_mass": round(rng.uniform(0.0, 0.3), 3),
                    "payload_mass": round(rng.uniform(0.0, 0.2), 3)},
            "control": {"rate_hz": rng.choice(rates)}, "joint": out}
    _size_drives(data, rng)
    _design_gains(data, rng)
    return _rounded(data)


def random_arm(seed: int, joints: int | None = None, max_rate_hz: float = 1000.0) -> ArmModel:
    """:func:`random_arm_dict` loaded as a model."""
    return model_from_dict(random_arm_dict(seed, joints, max_rate_hz), f"generated({seed})")


def _size_drives(data: dict, rng: random.Random) -> None:
    """Torque limits that brake every joint at its ``a_max`` anywhere within the limits,
    gravity and viscous drag at ``v_max`` against it, with a random margin; a gearmotor on
    some joints whose stall torque covers the limit."""
    model = model_from_dict(data, "generated")
    nrng = np.random.default_rng(rng.randrange(2**32))
    lo, hi = model.q_min, model.q_max
    need = np.zeros(model.n)
    for q in [nrng.uniform(lo, hi) for _ in range(_POSES)] + [lo, hi, np.zeros(model.n)]:
        m = np.abs(mass_matrix(model, q))
        need = np.maximum(need, m @ model.a_max + np.abs(gravity_torque(model, q)))
    for j, jd in enumerate(data["joint"]):
        drag = jd["drive"]["viscous"] * jd["limits"]["v_max"]
        limit = (need[j] + drag) * rng.uniform(1.3, 2.5)
        jd["drive"]["torque_limit"] = limit
        if rng.random() < 0.35:
            jd["motor"] = _motor(limit, jd["limits"]["v_max"], rng)


def _motor(torque: float, speed: float, rng: random.Random) -> dict:
    """A DC gearmotor that still gives ``MOTOR_MARGIN`` × ``torque`` (N·m) at ``speed``
    (rad/s), its back-EMF against the supply: the torque at the joint is
    g·kt·(V − g·kt·ω)/R, at most V²/(4Rω) over the gear ratios g."""
    volts = rng.choice([6.0, 12.0, 24.0])
    kt = rng.uniform(0.005, 0.05)
    need = MOTOR_MARGIN * torque
    ohm = min(rng.uniform(1.0, 10.0), volts**2 / (4 * speed * need) / 1.2)
    # the smaller root of g·kt·V − g²·kt²·ω = need·R: the least gear that gives the torque
    a, b, c = kt**2 * speed, -kt * volts, need * ohm
    gear = math.ceil((-b - math.sqrt(b * b - 4 * a * c)) / (2 * a))
    return {"supply_voltage": volts, "torque_constant": kt, "winding_resistance": ohm,
            "gear_ratio": float(max(1, gear))}


def redesign_gains(data: dict, joints: set[int], seed: str) -> dict:
    """``data`` with the gains of ``joints`` designed again (after a change to their
    encoders, say), from a random stream of its own (``seed``)."""
    data = copy.deepcopy(data)
    _design_gains(data, random.Random(seed), joints)
    return data


def _design_gains(data: dict, rng: random.Random, only: set[int] | None = None) -> None:
    """PD(+I) gains per joint (or of the joints in ``only``), checked on the sampled loop
    (see the module docstring)."""
    model = model_from_dict(data, "generated")
    rate = model.control.rate_hz
    dt = 1.0 / rate
    delay = model.control.computation_delay / dt
    for j, jd in enumerate(data["joint"]):
        if only is not None and j not in only:
            continue
        plant = analysis.linear_plant(model, j)
        limit = jd["drive"]["torque_limit"]
        count = 2 * math.pi / 2 ** jd["encoder"]["bits"]
        kd_max = KD_COUNT_SHARE * limit * dt / count
        zeta = rng.uniform(0.7, 1.1)
        integral = rng.uniform(0.0, 0.1)
        w = 2 * math.pi * rate / rng.uniform(15.0, 40.0)
        for _ in range(60):
            kd = min(2 * zeta * plant.inertia * w, kd_max)
            kp = plant.inertia * w * w + max(0.0, -plant.stiffness)
            gains = analysis.LoopGains(kp, kp * w * integral, kd)
            m = analysis.discrete_margins(plant, gains, dt, delay)
            if (analysis.discrete_stable(plant, gains, dt, delay)
                    and m.phase_margin >= PHASE_MARGIN_DEG
                    and m.gain_margin >= 10 ** (GAIN_MARGIN_DB / 20)):
                break
            w *= 0.85
        else:
            raise GeneratorError(f"seed {data['name']}: no stable gains for joint {j}")
        jd["gains"] = {"kp": kp, "ki": gains.ki, "kd": kd,
                       "i_limit": limit * rng.uniform(0.2, 0.6)}


def _rounded(data: dict) -> dict:
    """Every float to 6 significant digits, as a user would write them."""
    def r(v):
        if isinstance(v, float):
            return float(f"{v:.6g}")
        if isinstance(v, dict):
            return {k: r(x) for k, x in v.items()}
        if isinstance(v, list):
            return [r(x) for x in v]
        return v
    return r(copy.deepcopy(data))


# ----------------------------------------------------------------------------- TOML


def _value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def _table(lines: list[str], header: str, table: dict) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict | list)
               or (isinstance(v, list) and not any(isinstance(x, dict) for x in v))}
    if header:
        lines.append(header)
    lines += [f"{k} = {_value(v)}" for k, v in scalars.items()]
    prefix = header.strip("[]") + "." if header else ""
    for k, v in table.items():
        if isinstance(v, dict):
            lines.append("")
            _table(lines, f"[{prefix}{k}]", v)
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                lines.append("")
                _table(lines, f"[[{prefix}{k}]]", item)


def toml_text(data: dict, comment: str = "") -> str:
    """``data`` (an arm description) as TOML text that loads back equal."""
    lines = [f"# {c}" for c in comment.splitlines()]
    _table(lines, "", data)
    return "\n".join(lines) + "\n"
