"""The arm description: a TOML file loaded into an immutable, validated model.

The model is the single source of truth for every other layer. The file format is
documented in ``docs/arm-format.md``. Every user error raises
:class:`armloop.host.model.errors.ModelError` naming the file, the key and the problem.

Conventions: a planar serial chain of 1 to 6 revolute joints moving in a vertical
plane; gravity acts along -y; joint 1's angle is measured from the horizontal +x
axis, every later joint's angle relative to the previous link. Angles in radians
inside the model (the TOML gives position limits in degrees, keys ``*_deg``).
"""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from armloop.host.model.errors import ModelError, PlanningError

MAX_JOINTS = 6
_REQUIRED = object()


# ----------------------------------------------------------------------------- dataclasses


@dataclass(frozen=True)
class Link:
    """The rigid link driven by a joint. Lengths in m, mass in kg, inertia in kg·m²."""

    length: float
    mass: float
    com: float  # distance of the centre of mass from the joint axis, along the link
    inertia: float  # about the centre of mass (0 = point mass)


@dataclass(frozen=True)
class Limits:
    """Per-joint motion limits (rad, rad/s, rad/s², rad/s³)."""

    q_min: float
    q_max: float
    v_max: float
    a_max: float
    j_max: float


@dataclass(frozen=True)
class Drive:
    """Actuator as seen at the joint: reflected inertia J, viscous friction b, torque limit."""

    inertia: float  # kg·m²
    viscous: float  # N·m·s/rad
    torque_limit: float  # N·m


@dataclass(frozen=True)
class Encoder:
    """Position sensor. ``counts`` per revolution = 2**bits."""

    kind: str  # "quadrature" or "potentiometer"
    bits: int

    @property
    def counts(self) -> int:
        return 1 << self.bits

    @property
    def resolution(self) -> float:
        """One count in rad."""
        return 2.0 * math.pi / self.counts


@dataclass(frozen=True)
class Gains:
    """PID gains (SI: N·m/rad, N·m/(rad·s), N·m·s/rad) and the integral clamp (N·m)."""

    kp: float
    ki: float
    kd: float
    i_limit: float
    derivative_cutoff_hz: float  # 0 = derivative low-pass off


@dataclass(frozen=True)
class JointPlant:
    """Non-idealities of one joint in the plant simulator (each off at 0)."""

    coulomb: float = 0.0  # N·m, kinetic friction magnitude
    static: float = 0.0  # N·m, breakaway friction (>= coulomb when on)
    stribeck_velocity: float = 0.01  # rad/s, width of the static-to-Coulomb transition
    backlash: float = 0.0  # rad, total dead zone between motor and link
    stiffness: float = 0.0  # N·m/rad, joint spring between motor and link (0 = rigid)
    spring_damping: float = 0.0  # N·m·s/rad, damping in that spring
    motor_inertia_fraction: float = 0.5  # share of the drive inertia on the motor side


@dataclass(frozen=True)
class Motor:
    """DC motor and gearbox behind the drive (used for torque -> PWM duty).

    At stall, duty d (-1..1) gives joint torque gear_ratio·torque_constant·d·V/R, so the
    duty for torque τ is τ / (gear_ratio·torque_constant) · R / V, clamped to ±1.
    """

    supply_voltage: float  # V
    torque_constant: float  # N·m/A, at the motor shaft
    winding_resistance: float  # Ω
    gear_ratio: float  # motor turns per joint turn

    @property
    def stall_torque(self) -> float:
        """Joint torque (N·m) at full duty and zero speed."""
        return (self.gear_ratio * self.torque_constant * self.supply_voltage
                / self.winding_resistance)


PinRef = int | str  # an Arduino pin number (13) or name ("A0"); the board resolves it


@dataclass(frozen=True)
class Pins:
    """Wiring of one joint to the board (``armloop build`` checks it against the board).

    Quadrature encoders use ``encoder_a``/``encoder_b`` (pin-change interrupts), a
    potentiometer uses ``analog``; the H-bridge takes ``pwm`` (duty) and ``dir``.
    Each is None when not wired.
    """

    encoder_a: PinRef | None = None
    encoder_b: PinRef | None = None
    analog: PinRef | None = None
    pwm: PinRef | None = None
    dir: PinRef | None = None


@dataclass(frozen=True)
class Safety:
    """The board's fault thresholds for one joint (``[joint.safety]``, docs/safety.md)."""

    tracking_error: float | None = None  # rad; None: torque_limit / (2 kp), 8 counts .. 10°
    tracking_time: float = 0.1  # s the error must last
    stuck_time: float = 0.25  # s at full torque without one count of motion
    on_drive_fault: str = "limp"  # "limp" or "hold": the joint's reaction to STUCK / RUNAWAY


HOMING_METHODS = ("none", "rest", "switch", "index", "hard_stop")


@dataclass(frozen=True)
class Homing:
    """How the board learns a quadrature joint's pose after a boot (``[joint.homing]``,
    docs/safety.md "Homing").

    ``method``: ``"none"`` (the joint stays unhomed: the board refuses motion), ``"rest"``
    (the user states the joint powers up at rest at ``position``; ``armloop home --at-rest``
    restates it after a reset), ``"switch"``/``"index"`` (search toward ``direction`` until
    the input ``pin`` reads ``active``; that is ``position``), ``"hard_stop"`` (push toward
    ``direction`` with at most ``torque`` until the joint stops: that is ``position``).
    ``speed`` (rad/s) and ``torque`` (N·m) of the search; None: from the model
    (armloop.codegen.homing). Potentiometer joints are absolute and ignore it.
    """

    method: str = "none"
    position: float = 0.0  # rad
    direction: int = -1  # -1 toward negative angles, +1 toward positive
    pin: PinRef | None = None
    active: int = 0  # the input level that means "on the switch" (0 low, 1 high)
    speed: float | None = None  # rad/s
    torque: float | None = None  # N·m


@dataclass(frozen=True)
class EstopInput:
    """An emergency-stop input wired to the board (``[estop]``): latched while ``pin``
    reads ``active``; ``reaction`` ``"hold"`` (hold the commanded pose) or ``"limp"``
    (torque off)."""

    pin: PinRef
    active: int = 0
    reaction: str = "hold"


@dataclass(frozen=True)
class Joint:
    name: str
    link: Link
    limits: Limits
    drive: Drive
    encoder: Encoder
    gains: Gains
    plant: JointPlant
    motor: Motor | None = None  # None: full duty is the drive's torque_limit
    safety: Safety = field(default_factory=Safety)
    pins: Pins | None = None  # None: no wiring given (the firmware builds without pins)
    homing: Homing = field(default_factory=Homing)


@dataclass(frozen=True)
class Tip:
    gripper_mass: float
    payload_mass: float

    @property
    def mass(self) -> float:
        return self.gripper_mass + self.payload_mass


@dataclass(frozen=True)
class Control:
    rate_hz: float
    computation_delay: float  # s, from sampling the sensors to applying the output

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class Plant:
    """Whole-arm plant settings for the simulator."""

    step: float = 1e-4  # s, internal integration step
    quantize_encoders: bool = True
    saturate_torque: bool = True
    supply_limit: float = 0.0  # N·m of total |torque| the supply delivers (0 = stiff supply)
    supply_sag: float = 0.0  # fraction of torque lost per unit of total demand above the limit


@dataclass(frozen=True)
class ArmModel:
    """A validated arm description. Immutable; ``canonical()`` gives its hashable form."""

    name: str
    gravity: float
    joints: tuple[Joint, ...]
    tip: Tip
    control: Control
    plant: Plant
    source: str = field(default="<memory>", compare=False)
    estop: EstopInput | None = None

    @property
    def n(self) -> int:
        return len(self.joints)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def lengths(self) -> np.ndarray:
        return np.array([j.link.length for j in self.joints])

    @property
    def q_min(self) -> np.ndarray:
        return np.array([j.limits.q_min for j in self.joints])

    @property
    def q_max(self) -> np.ndarray:
        return np.array([j.limits.q_max for j in self.joints])

    @property
    def v_max(self) -> np.ndarray:
        return np.array([j.limits.v_max for j in self.joints])

    @property
    def a_max(self) -> np.ndarray:
        return np.array([j.limits.a_max for j in self.joints])

    @property
    def j_max(self) -> np.ndarray:
        return np.array([j.limits.j_max for j in self.joints])

    @property
    def reach(self) -> float:
        return float(self.lengths.sum())

    def canonical(self) -> str:
        """Canonical JSON of the model (sorted keys, no source path): input to the hash."""
        data = asdict(self)
        data.pop("source", None)
        return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)

    def model_hash(self) -> str:
        """SHA-256 of :meth:`canonical`, hex. Changes whenever any model number changes."""
        return hashlib.sha256(self.canonical().encode()).hexdigest()

    def with_gains(self, joint: int, **changes: float) -> ArmModel:
        """A copy with some gains of one joint replaced (used by tuning)."""

        joints = list(self.joints)
        joints[joint] = replace(joints[joint], gains=replace(joints[joint].gains, **changes))
        return replace(self, joints=tuple(joints))

    def check_within_limits(self, q: np.ndarray, what: str = "pose") -> None:
        """Raise :class:`PlanningError` if any joint value lies outside its limits."""

        q = np.asarray(q, dtype=float)
        for i, j in enumerate(self.joints):
            if not (j.limits.q_min - 1e-12 <= q[i] <= j.limits.q_max + 1e-12):
                raise PlanningError(
                    f"{what}: joint '{j.name}' at {math.degrees(q[i]):.4f}° is outside its "
                    f"limits [{math.degrees(j.limits.q_min):.4f}°, "
                    f"{math.degrees(j.limits.q_max):.4f}°]"
                )


# ----------------------------------------------------------------------------- schema

Check = Callable[[Any], str | None]


def _positive(v: float) -> str | None:
    return None if v > 0 else f"must be > 0, got {v}"


def _non_negative(v: float) -> str | None:
    return None if v >= 0 else f"must be >= 0, got {v}"


def _fraction(v: float) -> str | None:
    return None if 0 <= v <= 1 else f"must be between 0 and 1, got {v}"


def _bits(v: int) -> str | None:
    return None if 4 <= v <= 24 else f"must be between 4 and 24 bits, got {v}"


def _kind(v: str) -> str | None:
    ok = ("quadrature", "potentiometer")
    return None if v in ok else f"must be one of {', '.join(ok)}, got {v!r}"


def _method(v: str) -> str | None:
    return None if v in HOMING_METHODS else (
        f"must be one of {', '.join(HOMING_METHODS)}, got {v!r}")


def _direction(v: str) -> str | None:
    ok = ("negative", "positive")
    return None if v in ok else f"must be one of {', '.join(ok)}, got {v!r}"


def _level(v: str) -> str | None:
    ok = ("low", "high")
    return None if v in ok else f"must be one of {', '.join(ok)}, got {v!r}"


def _reaction(v: str) -> str | None:
    ok = ("limp", "hold")
    return None if v in ok else f"must be one of {', '.join(ok)}, got {v!r}"


def _name(v: str) -> str | None:
    if not v or not (v[0].isalpha() and all(c.isalnum() or c == "_" for c in v)):
        return f"must be an identifier (letters, digits, _; starting with a letter), got {v!r}"
    return None


class _Reader:
    """Reads one TOML table against a schema, collecting the path for error messages."""

    def __init__(self, source: str, table: Any, path: str) -> None:
        self.source, self.path = source, path
        if not isinstance(table, Mapping):
            raise ModelError(source, path or "<top>", f"must be a table, got {_tname(table)}")
        self.table = dict(table)
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def get(self, name: str, kind: type, default: Any = _REQUIRED, check: Check | None = None):
        self.used.add(name)
        if name not in self.table:
            if default is _REQUIRED:
                raise ModelError(self.source, self.key(name), "missing (required)")
            return default
        value = self.table[name]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if kind is float and isinstance(value, float) and not math.isfinite(value):
            raise ModelError(self.source, self.key(name), f"must be finite, got {value}")
        if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
            raise ModelError(
                self.source,
                self.key(name),
                f"must be {_tname_of(kind)}, got {_tname(value)} {value!r}",
            )
        if check is not None and (problem := check(value)) is not None:
            raise ModelError(self.source, self.key(name), problem)
        return value

    def sub(self, name: str, required: bool = False) -> _Reader:
        self.used.add(name)
        if name not in self.table:
            if required:
                raise ModelError(self.source, self.key(name), "missing (required table)")
            return _Reader(self.source, {}, self.key(name))
        return _Reader(self.source, self.table[name], self.key(name))

    def done(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            known = ", ".join(sorted(self.used)) or "none"
            raise ModelError(
                self.source, self.key(unknown[0]), f"unknown key (known here: {known})"
            )


def _tname_of(kind: type) -> str:
    return {float: "a number", int: "an integer", str: "a string", bool: "true or false"}.get(
        kind, kind.__name__
    )


def _tname(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, list):
        return "array"
    if isinstance(value, Mapping):
        return "table"
    return type(value).__name__


# ----------------------------------------------------------------------------- loading


def _read_joint(source: str, table: Any, index: int) -> Joint:
    r = _Reader(source, table, f"joint[{index}]")
    name = r.get("name", str, check=_name)

    lk = r.sub("link", required=True)
    length = lk.get("length", float, check=_positive)
    link = Link(
        length=length,
        mass=lk.get("mass", float, check=_non_negative),
        com=lk.get("com", float, length / 2.0, check=_non_negative),
        inertia=lk.get("inertia", float, 0.0, check=_non_negative),
    )
    lk.done()
    if link.com > link.length:
        raise ModelError(source, lk.key("com"), f"{link.com} m lies beyond the link's length")

    li = r.sub("limits", required=True)
    q_min_deg = li.get("position_min_deg", float)
    q_max_deg = li.get("position_max_deg", float)
    if not q_min_deg < q_max_deg:
        raise ModelError(
            source,
            li.key("position_min_deg"),
            f"limits reversed or empty: min {q_min_deg}° must be < max {q_max_deg}°",
        )
    if q_max_deg - q_min_deg > 360.0 + 1e-9:
        raise ModelError(source, li.key("position_max_deg"), "range exceeds one turn (360°)")
    limits = Limits(
        q_min=math.radians(q_min_deg),
        q_max=math.radians(q_max_deg),
        v_max=li.get("v_max", float, check=_positive),
        a_max=li.get("a_max", float, check=_positive),
        j_max=li.get("j_max", float, check=_positive),
    )
    li.done()

    dr = r.sub("drive", required=True)
    drive = Drive(
        inertia=dr.get("inertia", float, check=_positive),
        viscous=dr.get("viscous", float, 0.0, check=_non_negative),
        torque_limit=dr.get("torque_limit", float, check=_positive),
    )
    dr.done()

    en = r.sub("encoder", required=True)
    encoder = Encoder(
        kind=en.get("kind", str, "quadrature", check=_kind),
        bits=en.get("bits", int, check=_bits),
    )
    en.done()

    ga = r.sub("gains", required=True)
    gains = Gains(
        kp=ga.get("kp", float, check=_non_negative),
        ki=ga.get("ki", float, 0.0, check=_non_negative),
        kd=ga.get("kd", float, 0.0, check=_non_negative),
        i_limit=ga.get("i_limit", float, drive.torque_limit, check=_non_negative),
        derivative_cutoff_hz=ga.get("derivative_cutoff_hz", float, 0.0, check=_non_negative),
    )
    ga.done()
    if gains.i_limit > drive.torque_limit:
        raise ModelError(
            source,
            ga.key("i_limit"),
            f"{gains.i_limit} N·m exceeds the drive's torque_limit {drive.torque_limit} N·m",
        )

    pl = r.sub("plant")
    d = JointPlant()
    plant = JointPlant(
        coulomb=pl.get("coulomb", float, d.coulomb, check=_non_negative),
        static=pl.get("static", float, d.static, check=_non_negative),
        stribeck_velocity=pl.get("stribeck_velocity", float, d.stribeck_velocity, check=_positive),
        backlash=math.radians(pl.get("backlash_deg", float, 0.0, check=_non_negative)),
        stiffness=pl.get("stiffness", float, d.stiffness, check=_non_negative),
        spring_damping=pl.get("spring_damping", float, d.spring_damping, check=_non_negative),
        motor_inertia_fraction=pl.get(
            "motor_inertia_fraction", float, d.motor_inertia_fraction, check=_fraction
        ),
    )
    pl.done()
    if plant.static and plant.static < plant.coulomb:
        raise ModelError(
            source, pl.key("static"), f"static friction {plant.static} < coulomb {plant.coulomb}"
        )
    motor = None
    if "motor" in r.table:
        mo = r.sub("motor")
        motor = Motor(
            supply_voltage=mo.get("supply_voltage", float, check=_positive),
            torque_constant=mo.get("torque_constant", float, check=_positive),
            winding_resistance=mo.get("winding_resistance", float, check=_positive),
            gear_ratio=mo.get("gear_ratio", float, 1.0, check=_positive),
        )
        mo.done()
    sa = r.sub("safety")
    ds = Safety()
    err_deg = sa.get("tracking_error_deg", float, None, check=_positive)
    safety = Safety(
        tracking_error=None if err_deg is None else math.radians(err_deg),
        tracking_time=sa.get("tracking_time", float, ds.tracking_time, check=_positive),
        stuck_time=sa.get("stuck_time", float, ds.stuck_time, check=_positive),
        on_drive_fault=sa.get("on_drive_fault", str, ds.on_drive_fault, check=_reaction),
    )
    sa.done()
    pins = _read_pins(r, encoder.kind) if "pins" in r.table else None
    homing = _read_homing(r, limits, drive, encoder.kind)
    r.done()
    return Joint(name, link, limits, drive, encoder, gains, plant, motor, safety=safety, pins=pins,
                 homing=homing)


def _read_homing(r: _Reader, limits: Limits, drive: Drive, kind: str) -> Homing:
    ho = r.sub("homing")
    method = ho.get("method", str, "none", check=_method)
    searches = method in ("switch", "index", "hard_stop")
    pos_deg = ho.get("position_deg", float, 0.0 if method in ("none", "rest") else None)
    if pos_deg is None:
        raise ModelError(ho.source, ho.key("position_deg"),
                         f"missing: homing by {method} needs the joint angle it finds")
    direction = ho.get("direction", str, "negative" if not searches else None,
                       check=_direction)
    if direction is None:
        raise ModelError(ho.source, ho.key("direction"),
                         f"missing: homing by {method} searches toward \"negative\" or "
                         "\"positive\" angles")
    pin = None
    if method in ("switch", "index"):
        ho.used.add("pin")
        if "pin" not in ho.table:
            raise ModelError(ho.source, ho.key("pin"), f"missing: homing by {method} reads an "
                             "input pin")
        pin = ho.table["pin"]
        if (problem := _pin(pin)) is not None:
            raise ModelError(ho.source, ho.key("pin"), problem)
        pin = pin.upper() if isinstance(pin, str) else pin
    active = ho.get("active", str, "low", check=_level)
    speed_deg = ho.get("speed_deg_s", float, None, check=_positive)
    torque = ho.get("torque", float, None, check=_positive)
    ho.done()
    position = math.radians(pos_deg)
    if method != "none" and not limits.q_min <= position <= limits.q_max:
        raise ModelError(ho.source, ho.key("position_deg"),
                         f"{pos_deg}° is outside the joint's limits "
                         f"[{math.degrees(limits.q_min):g}°, {math.degrees(limits.q_max):g}°]: "
                         "the board holds the homed pose, which must be inside them")
    if torque is not None and torque > drive.torque_limit:
        raise ModelError(ho.source, ho.key("torque"), f"{torque} N·m exceeds the drive's "
                         f"torque_limit {drive.torque_limit} N·m")
    if speed_deg is not None and math.radians(speed_deg) > limits.v_max:
        raise ModelError(ho.source, ho.key("speed_deg_s"), f"{speed_deg}°/s exceeds the "
                         f"joint's v_max {math.degrees(limits.v_max):.4g}°/s")
    if kind == "potentiometer" and method != "none":
        raise ModelError(ho.source, ho.key("method"), "a potentiometer joint is absolute and "
                         "needs no homing: remove [joint.homing]")
    return Homing(method, position, -1 if direction == "negative" else 1, pin,
                  1 if active == "high" else 0,
                  None if speed_deg is None else math.radians(speed_deg), torque)


def _pin(v: Any) -> str | None:
    if isinstance(v, bool) or not isinstance(v, int | str):
        return f"must be a pin number or name (13, \"A0\"), got {_tname(v)} {v!r}"
    if isinstance(v, int) and not 0 <= v <= 99:
        return f"must be a pin number from 0 to 99, got {v}"
    if isinstance(v, str) and not (v[:1].upper() in ("A", "D") and v[1:].isdigit()):
        return f"must be a pin name like \"A0\" or \"D7\", got {v!r}"
    return None


def _read_pins(r: _Reader, kind: str) -> Pins:
    pi = r.sub("pins")
    values = {}
    for key in ("encoder_a", "encoder_b", "analog", "pwm", "dir"):
        pi.used.add(key)
        if key in pi.table:
            v = pi.table[key]
            if (problem := _pin(v)) is not None:
                raise ModelError(pi.source, pi.key(key), problem)
            values[key] = v.upper() if isinstance(v, str) else v
    pi.done()
    pins = Pins(**values)
    if kind == "quadrature":
        if pins.analog is not None:
            raise ModelError(pi.source, pi.key("analog"), "a quadrature encoder has no analog pin")
        if (pins.encoder_a is None) != (pins.encoder_b is None):
            missing = "encoder_b" if pins.encoder_b is None else "encoder_a"
            raise ModelError(pi.source, pi.key(missing), "a quadrature encoder needs both A and B")
    else:
        for key in ("encoder_a", "encoder_b"):
            if getattr(pins, key) is not None:
                raise ModelError(pi.source, pi.key(key), f"a potentiometer uses 'analog', "
                                 f"not {key}")
    if (pins.pwm is None) != (pins.dir is None):
        missing = "dir" if pins.dir is None else "pwm"
        raise ModelError(pi.source, pi.key(missing), "the H-bridge needs both pwm and dir")
    return pins


def model_from_dict(data: Mapping[str, Any], source: str = "<memory>") -> ArmModel:
    """Validate a parsed arm description and build the model."""
    r = _Reader(source, data, "")
    name = r.get("name", str)
    gravity = r.get("gravity", float, 9.81, check=_non_negative)

    r.used.add("joint")
    raw_joints = r.table.get("joint")
    if raw_joints is None:
        raise ModelError(source, "joint", "missing: at least one [[joint]] table is required")
    if not isinstance(raw_joints, list):
        raise ModelError(source, "joint", "must be an array of tables ([[joint]])")
    if not 1 <= len(raw_joints) <= MAX_JOINTS:
        raise ModelError(
            source, "joint", f"a chain has 1 to {MAX_JOINTS} joints, got {len(raw_joints)}"
        )
    joints = tuple(_read_joint(source, t, i) for i, t in enumerate(raw_joints))
    names = [j.name for j in joints]
    for i, nm in enumerate(names):
        if nm in names[:i]:
            raise ModelError(source, f"joint[{i}].name", f"duplicate joint name {nm!r}")
    seen_pins: dict[PinRef, str] = {}
    for i, jt in enumerate(joints):
        for key, v in asdict(jt.pins).items() if jt.pins else ():
            if v is None:
                continue
            ref = int(v[1:]) if isinstance(v, str) and v.startswith("D") else v
            where = f"joint[{i}].pins.{key}"
            if ref in seen_pins:
                raise ModelError(source, where, f"pin {v} is already {seen_pins[ref]}")
            seen_pins[ref] = where

    tp = r.sub("tip")
    tip = Tip(
        gripper_mass=tp.get("gripper_mass", float, 0.0, check=_non_negative),
        payload_mass=tp.get("payload_mass", float, 0.0, check=_non_negative),
    )
    tp.done()

    ct = r.sub("control", required=True)
    rate = ct.get("rate_hz", float, check=_positive)
    control = Control(
        rate_hz=rate,
        computation_delay=ct.get("computation_delay", float, 0.5 / rate, check=_non_negative),
    )
    ct.done()
    if control.computation_delay > control.dt:
        raise ModelError(
            source,
            "control.computation_delay",
            f"{control.computation_delay} s is longer than one control period ({control.dt} s)",
        )

    pl = r.sub("plant")
    d = Plant()
    plant = Plant(
        step=pl.get("step", float, d.step, check=_positive),
        quantize_encoders=pl.get("quantize_encoders", bool, d.quantize_encoders),
        saturate_torque=pl.get("saturate_torque", bool, d.saturate_torque),
        supply_limit=pl.get("supply_limit", float, d.supply_limit, check=_non_negative),
        supply_sag=pl.get("supply_sag", float, d.supply_sag, check=_fraction),
    )
    pl.done()
    if plant.step > control.dt:
        raise ModelError(
            source,
            "plant.step",
            f"{plant.step} s is coarser than the control period {control.dt} s",
        )
    estop = None
    if "estop" in r.table:
        es = r.sub("estop")
        es.used.add("pin")
        if "pin" not in es.table:
            raise ModelError(source, es.key("pin"), "missing: the e-stop input's pin")
        epin = es.table["pin"]
        if (problem := _pin(epin)) is not None:
            raise ModelError(source, es.key("pin"), problem)
        estop = EstopInput(epin.upper() if isinstance(epin, str) else epin,
                           1 if es.get("active", str, "low", check=_level) == "high" else 0,
                           es.get("reaction", str, "hold", check=_reaction))
        es.done()
    r.done()
    return ArmModel(name, gravity, joints, tip, control, plant, source, estop)


def load_model(path: str | Path) -> ArmModel:
    """Load and validate an arm description TOML file."""
    p = Path(path)
    source = str(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ModelError(source, "<file>", "no such file") from None
    except OSError as exc:
        raise ModelError(source, "<file>", f"cannot be read: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise ModelError(source, "<file>", f"not a text file (not UTF-8: byte {exc.start})"
                         ) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(source, "<syntax>", f"not valid TOML: {exc}") from None
    return model_from_dict(data, source)
