"""The simulated arm: rigid-body dynamics plus switchable non-idealities.

The plant integrates the arm at a fixed internal step ``h`` (``model.plant.step``,
default 0.1 ms). Method (details in ``docs/simulation.md``):

* classical RK4 over each step for positions and velocities, with the applied torque,
  viscous friction, dry friction, the joint spring and the backlash contact evaluated
  at every stage;
* the configuration-dependent rigid-body terms M(q), C(q, q̇)q̇ and g(q) evaluated every
  RIGID_INTERVAL (0.5 ms) at the predicted middle of that interval and held (a midpoint
  rule, second order; the arm's own time constants are > 10 ms);
* dry friction by a Karnopp stick/slip switch decided at the start of every step: a
  coordinate at rest stays stuck while the torque needed to hold it is below the
  breakaway level, and a slipping coordinate whose velocity changes sign within a step
  is stopped there. Sticking is exact (zero velocity, no creep), which a regularised
  friction law would only approach at a much finer step;
* hard stops (:class:`HardStop`) as a one-sided constraint on a link: a link that
  reaches its stop within a step ends the step exactly on it after an inelastic impact
  (the coupled links feel the impulse through M), and stays there, held like a stuck
  coordinate, while the net torque pushes it into the stop; a torque away frees it at
  once. No contact stiffness: no penetration at all and nothing stiff to resolve.

M, C and g come from :mod:`armloop.host.model.dynamics`. Calling it that often would cost 0.1–0.5 ms
per call, so the plant fits the planar chain's exact structure once (M is affine in
the cosines of relative link angles, g in the cosines of absolute angles), checks the
fit against :mod:`armloop.host.model.dynamics` at random poses and velocities to 1e-9, then
evaluates
it in plain floats.

With backlash or flexibility the state has a motor side and a link side per joint: the
motor carries ``motor_inertia_fraction × drive.inertia``, the link the rest of the
drive inertia plus the links; friction and the drive's viscous damping act on the
motor; the encoder measures the LINK angle. Units: SI (rad, rad/s, N·m, s).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from operator import mul

import numpy as np

from armloop.host.model import dynamics
from armloop.host.model.arm import ArmModel
from armloop.host.model.errors import ArmloopError

NONIDEALITIES = (
    "viscous", "coulomb", "static", "backlash", "flexibility", "quantization", "saturation",
    "supply",
)
# Backlash without a spring: the meshing teeth are a stiff damped contact whose natural
# frequency is CONTACT_OMEGA_H / h (well resolved by RK4) and damping ratio CONTACT_ZETA.
CONTACT_OMEGA_H = 0.3
CONTACT_ZETA = 0.7
# M(q), C(q, q̇)q̇ and g(q) are re-evaluated every RIGID_INTERVAL s (a whole number of
# internal steps, at least one) at the predicted middle of that interval and held.
RIGID_INTERVAL = 5e-4
# A user spring must satisfy ω·h <= MAX_OMEGA_H to be integrated accurately.
MAX_OMEGA_H = 0.5


def parse_nonideal(spec: str | Iterable[str] | None, model: ArmModel) -> frozenset[str]:
    """The set of enabled non-idealities.

    ``None``: what the model switches on (its nonzero friction, backlash and stiffness,
    its ``quantize_encoders`` / ``saturate_torque`` flags, a nonzero ``supply_limit``);
    ``"all"``; ``"none"``; a comma-separated string or an iterable of names.
    """
    if spec is None:
        return default_nonideal(model)
    if isinstance(spec, str):
        if spec.strip() == "all":
            return frozenset(NONIDEALITIES)
        if spec.strip() in ("", "none"):
            return frozenset()
        spec = [s.strip() for s in spec.split(",") if s.strip()]
    names = frozenset(spec)
    if "all" in names:
        return frozenset(NONIDEALITIES)
    unknown = sorted(names - set(NONIDEALITIES))
    if unknown:
        raise ArmloopError(
            f"unknown non-ideality {unknown[0]!r}; known: {', '.join(NONIDEALITIES)}, all, none"
        )
    return names


def default_nonideal(model: ArmModel) -> frozenset[str]:
    """The non-idealities the model's own numbers switch on."""
    on = set()
    js = model.joints
    if any(j.drive.viscous > 0 for j in js):
        on.add("viscous")
    if any(j.plant.coulomb > 0 for j in js):
        on.add("coulomb")
    if any(j.plant.static > 0 for j in js):
        on.add("static")
    if any(j.plant.backlash > 0 for j in js):
        on.add("backlash")
    if any(j.plant.stiffness > 0 for j in js):
        on.add("flexibility")
    if model.plant.quantize_encoders:
        on.add("quantization")
    if model.plant.saturate_torque:
        on.add("saturation")
    if model.plant.supply_limit > 0:
        on.add("supply")
    return frozenset(on)


# ----------------------------------------------------------------------------- rigid terms


class RigidTerms:
    """Fast M(q) and h(q, q̇) = C(q, q̇)q̇ + g(q) of the planar chain, from
    armloop.host.model.dynamics.

    ``form="full"``: M = A0 + Σ_p A_p cos ψ_p with ψ_p = φ_j − φ_i the relative angle of
    links i < j, g = Σ_j G_j cos φ_j, Coriolis from the Christoffel symbols of that M.
    ``form="simplified"``: M = diag(drive inertia), h = g(q) (the seed's model).
    Drive inertia is included in M; viscous friction is not (the plant adds it).
    """

    def __init__(self, model: ArmModel, form: str = "full") -> None:
        if form not in dynamics.FORMS:
            raise ArmloopError(f"plant form must be one of {', '.join(dynamics.FORMS)}, "
                               f"got {form!r}")
        self.form = form
        n = self.n = model.n
        rng = np.random.default_rng(12345)
        pairs = [(i, j) for j in range(n) for i in range(j)]
        self.sel = [[1.0 if i < k <= j else 0.0 for k in range(n)] for i, j in pairs]
        k_fit = 4 * (len(pairs) + n + 2)
        qs = rng.uniform(-math.pi, math.pi, (k_fit, n))
        phi = np.cumsum(qs, axis=1)
        g_fit = dynamics.gravity_torque(model, qs)
        coef, *_ = np.linalg.lstsq(np.cos(phi), g_fit, rcond=None)  # (n basis, n joints)
        self.gc = coef.T.tolist()  # gc[k][j]: joint k's torque per cos φ_j
        if form == "full":
            psi = qs @ np.array(self.sel).T if pairs else np.zeros((k_fit, 0))
            basis = np.hstack([np.ones((k_fit, 1)), np.cos(psi)])
            m_fit = dynamics.mass_matrix(model, qs).reshape(k_fit, n * n)
            mc, *_ = np.linalg.lstsq(basis, m_fit, rcond=None)
            mc = mc.reshape(len(pairs) + 1, n, n)
            self.a0 = mc[0].tolist()
            self.ap = [a.tolist() for a in mc[1:]]
        else:
            inertia = [j.drive.inertia for j in model.joints]
            self.a0 = [[inertia[k] if k == m else 0.0 for m in range(n)] for k in range(n)]
            self.ap = []
        self._verify(model, rng)

    def _verify(self, model: ArmModel, rng: np.random.Generator) -> None:
        qs = rng.uniform(-math.pi, math.pi, (6, self.n))
        qds = rng.uniform(-3.0, 3.0, (6, self.n))
        zero = np.zeros(self.n)
        viscous = np.array([j.drive.viscous for j in model.joints])
        for q, qd in zip(qs, qds, strict=True):
            m, h = self.evaluate(q.tolist(), qd.tolist())
            ref_h = dynamics.inverse_dynamics(model, q, qd, zero, form=self.form) - viscous * qd
            if self.form == "full":
                ref_m = dynamics.mass_matrix(model, q)
            else:
                ref_m = np.diag([j.drive.inertia for j in model.joints])
            scale_m = max(1.0, float(np.abs(ref_m).max()))
            scale_h = max(1.0, float(np.abs(ref_h).max()))
            if (np.abs(np.array(m) - ref_m).max() > 1e-9 * scale_m
                    or np.abs(np.array(h) - ref_h).max() > 1e-9 * scale_h):
                raise RuntimeError("plant: the fitted rigid-body terms disagree with "
                                   "armloop.host.model.dynamics; "
                                   "its structure is not the planar chain's")

    def evaluate(self, q: list[float], qd: list[float]) -> tuple[list[list[float]], list[float]]:
        """M (n×n, kg·m²) and h = C q̇ + g (n, N·m) at (q, q̇), as lists of floats."""
        n = self.n
        cos, sin = math.cos, math.sin
        phi, acc = [], 0.0
        for x in q:
            acc += x
            phi.append(cos(acc))
        h = [sum(gk[j] * phi[j] for j in range(n)) for gk in self.gc]
        m = [row[:] for row in self.a0]
        for p, ap in enumerate(self.ap):
            s = self.sel[p]
            psi = sum(s[k] * q[k] for k in range(n))
            cp, sp = cos(psi), sin(psi)
            sig = sum(s[k] * qd[k] for k in range(n))  # ψ̇_p
            apqd = [sum(ap[k][j] * qd[j] for j in range(n)) for k in range(n)]
            quad = sum(qd[k] * apqd[k] for k in range(n))
            for k in range(n):
                row, mk = ap[k], m[k]
                for j in range(n):
                    mk[j] += row[j] * cp
                # c_k = Σ_ij (∂M_kj/∂q_i − ½ ∂M_ij/∂q_k) q̇_i q̇_j, ∂M/∂q_i = −Σ_p A_p sin ψ_p s_p[i]
                h[k] += -sp * sig * apqd[k] + 0.5 * sp * s[k] * quad
        return m, h


def _inverse(a: list[list[float]]) -> list[list[float]]:
    """Inverse of a small dense matrix (Gauss–Jordan with partial pivoting)."""
    n = len(a)
    if n == 1:
        return [[1.0 / a[0][0]]]
    if n == 2:
        (p, q), (r, s) = a
        det = p * s - q * r
        return [[s / det, -q / det], [-r / det, p / det]]
    w = [row[:] + [1.0 if i == j else 0.0 for j in range(n)] for i, row in enumerate(a)]
    for c in range(n):
        piv = max(range(c, n), key=lambda i: abs(w[i][c]))
        w[c], w[piv] = w[piv], w[c]
        inv = 1.0 / w[c][c]
        w[c] = [x * inv for x in w[c]]
        for i in range(n):
            if i != c and w[i][c] != 0.0:
                f = w[i][c]
                wi, wc = w[i], w[c]
                w[i] = [wi[k] - f * wc[k] for k in range(2 * n)]
    return [row[n:] for row in w]


# ----------------------------------------------------------------------------- the plant


@dataclass(frozen=True)
class JointDrivetrain:
    """The per-joint numbers the plant uses after switching (for reports and tests)."""

    motor_inertia: float  # kg·m² (split state only)
    viscous: float  # N·m·s/rad
    coulomb: float  # N·m
    breakaway: float  # N·m
    backlash: float  # rad, total dead zone
    stiffness: float  # N·m/rad (the contact stiffness when backlash has no spring)
    damping: float  # N·m·s/rad


@dataclass(frozen=True)
class HardStop:
    """A mechanical end stop on joint ``joint``'s link at ``angle`` (rad). ``side`` is the
    end of travel it sits at: +1 the upper end (the link stays at q <= angle), -1 the
    lower end (q >= angle)."""

    joint: int
    angle: float
    side: int

    def passed(self, q: float) -> bool:
        """True when the link angle ``q`` is beyond the stop (not on it)."""
        return (q - self.angle) * self.side > 0.0


def _as_stops(stops: Iterable, model: ArmModel, q0: list[float]) -> tuple[HardStop, ...]:
    out = []
    for s in stops:
        try:
            st = s if isinstance(s, HardStop) else HardStop(*s)
        except TypeError:
            raise ArmloopError(f"hard stop {s!r}: expected (joint, angle_rad, side)") from None
        joint, angle, side = st.joint, st.angle, st.side
        if not (isinstance(joint, int) and 0 <= joint < model.n):
            raise ArmloopError(f"hard stop {s!r}: joint must be 0..{model.n - 1}")
        if not math.isfinite(angle):
            raise ArmloopError(f"hard stop {s!r}: the angle must be finite (rad)")
        if side not in (1, -1):
            raise ArmloopError(f"hard stop {s!r}: side must be +1 (upper end of travel, "
                               "q <= angle) or -1 (lower end, q >= angle)")
        st = HardStop(joint, float(angle), int(side))
        if st.passed(q0[joint]):
            raise ArmloopError(
                f"hard stop at {angle:.6g} rad on joint '{model.joints[joint].name}': the "
                f"starting angle {q0[joint]:.6g} rad is already past it")
        out.append(st)
    return tuple(out)


class ArmPlant:
    """The simulated arm. State: link angles/velocities and, if split, motor ones.

    ``enabled``: the non-idealities switched on (see :func:`parse_nonideal`); ``form``:
    rigid-body dynamics "full" or "simplified"; ``step``: internal step in s (default
    ``model.plant.step``); ``q0``/``qd0``: initial link angles/velocities (rad, rad/s);
    the motor side starts aligned with the link (centred in the backlash). ``stops``:
    :class:`HardStop` (or ``(joint, angle, side)`` tuples) the links cannot pass.
    """

    def __init__(self, model: ArmModel, enabled: Iterable[str] | str | None = None,
                 form: str = "full", step: float | None = None, q0=None, qd0=None,
                 stops: Iterable[HardStop | tuple] = ()) -> None:
        self.model = model
        self.enabled = parse_nonideal(enabled, model)
        self.form = form
        self.h = float(model.plant.step if step is None else step)
        if not (self.h > 0 and math.isfinite(self.h)):
            raise ArmloopError(f"plant step must be a positive time in s, got {step}")
        n = self.n = model.n
        en = self.enabled
        self.rigid = RigidTerms(model, form)
        self.split = bool(("backlash" in en and any(j.plant.backlash > 0 for j in model.joints))
                          or ("flexibility" in en
                              and any(j.plant.stiffness > 0 for j in model.joints)))
        self.lo = n if self.split else 0  # index of the first link coordinate
        self.resolution = [j.encoder.resolution for j in model.joints]
        self.quantize = "quantization" in en
        self.torque_limit = [j.drive.torque_limit for j in model.joints]
        self.saturate = "saturation" in en
        self.supply_limit = model.plant.supply_limit if "supply" in en else 0.0
        self.supply_sag = model.plant.supply_sag

        q0 = [0.0] * n if q0 is None else [float(x) for x in np.broadcast_to(q0, (n,))]
        qd0 = [0.0] * n if qd0 is None else [float(x) for x in np.broadcast_to(qd0, (n,))]
        self.pos = (q0 + q0) if self.split else list(q0)
        self.vel = (qd0 + qd0) if self.split else list(qd0)
        self._acc_link = [0.0] * n

        m0, _ = self.rigid.evaluate(q0, [0.0] * n)
        train = []
        for i, j in enumerate(model.joints):
            p = j.plant
            jm = p.motor_inertia_fraction * j.drive.inertia if self.split else 0.0
            if self.split and jm <= 0:
                raise ArmloopError(f"joint '{j.name}': plant.motor_inertia_fraction must be > 0 "
                                   "to simulate backlash or flexibility")
            fc = p.coulomb if "coulomb" in en else 0.0
            fs = (p.static if p.static > 0 else p.coulomb) if "static" in en else fc
            if "static" in en and "coulomb" not in en:
                fc = 0.0
            bl = p.backlash if "backlash" in en else 0.0
            k = c = 0.0
            if self.split:
                jl = m0[i][i] - jm
                jeff = 1.0 / (1.0 / jm + 1.0 / jl)
                if "flexibility" in en and p.stiffness > 0:
                    k, c = p.stiffness, p.spring_damping
                    omega = math.sqrt(k / jeff)
                    if omega * self.h > MAX_OMEGA_H:
                        raise ArmloopError(
                            f"joint '{j.name}': stiffness {k} N·m/rad resonates at "
                            f"{omega / (2 * math.pi):.1f} Hz, too fast for plant.step {self.h} "
                            f"s; use plant.step <= {MAX_OMEGA_H / omega:.2e} s")
                else:
                    omega = CONTACT_OMEGA_H / self.h
                    k = omega * omega * jeff
                    c = 2.0 * CONTACT_ZETA * omega * jeff
            train.append(JointDrivetrain(
                motor_inertia=jm,
                viscous=j.drive.viscous if "viscous" in en else 0.0,
                coulomb=fc, breakaway=max(fs, fc), backlash=bl, stiffness=k, damping=c))
        self.drivetrain = tuple(train)
        self._jm = [d.motor_inertia for d in train]
        self._b = [d.viscous for d in train]
        self._fc = [d.coulomb for d in train]
        self._fs = [d.breakaway for d in train]
        self._vs = [j.plant.stribeck_velocity for j in model.joints]
        self._dry = [d.breakaway > 0 for d in train]
        self._bh = [0.5 * d.backlash for d in train]
        self._k = [d.stiffness for d in train]
        self._c = [d.damping for d in train]
        self._dir = [0.0] * n  # friction direction of each dry coordinate this step
        self._stuck = [False] * (2 * n if self.split else n)
        self._any_dry = any(self._dry)
        self.stops = _as_stops(stops, model, q0)
        # per stop: (the link's coordinate, angle, side)
        self._stops = [(self.lo + st.joint, st.angle, st.side) for st in self.stops]
        self.rigid_every = max(1, int(RIGID_INTERVAL / self.h + 1e-9))
        self._since_rigid = 0
        self._inv_cache: dict = {}
        self._mg: list = []
        self._hv: list = []

    # -- state ---------------------------------------------------------------------------

    @property
    def q(self) -> np.ndarray:
        """True link angles (rad)."""
        return np.array(self.pos[self.lo:self.lo + self.n])

    @property
    def qd(self) -> np.ndarray:
        """True link velocities (rad/s)."""
        return np.array(self.vel[self.lo:self.lo + self.n])

    @property
    def q_motor(self) -> np.ndarray:
        """Motor-side angles (rad); the link angles when the state is not split."""
        return np.array(self.pos[:self.n])

    @property
    def qd_motor(self) -> np.ndarray:
        return np.array(self.vel[:self.n])

    def measure(self) -> np.ndarray:
        """What the encoders read: the link angle, floored to whole counts if quantised."""
        q = self.pos[self.lo:self.lo + self.n]
        if not self.quantize:
            return np.array(q)
        return np.array([math.floor(x / r) * r for x, r in zip(q, self.resolution, strict=True)])

    def resonance_hz(self, q=None) -> np.ndarray:
        """Per joint, the two-mass resonance f = √(k(1/Jm + 1/Jl))/2π (Hz), other joints
        held; nan where the joint is rigid. Jl is the link side's diagonal inertia at q."""
        q = self.q.tolist() if q is None else [float(x) for x in q]
        m, _ = self.rigid.evaluate(q, [0.0] * self.n)
        out = np.full(self.n, np.nan)
        for i, d in enumerate(self.drivetrain):
            if self.split and d.stiffness > 0:
                jl = m[i][i] - d.motor_inertia
                out[i] = math.sqrt(d.stiffness * (1 / d.motor_inertia + 1 / jl)) / (2 * math.pi)
        return out

    def applied_torque(self, command) -> np.ndarray:
        """The torque the drives deliver for a command (N·m): saturated to ±torque_limit,
        then, if Σ|τ| exceeds the supply limit L, every joint scaled by
        s = clip(1 − sag·(Σ|τ| − L), 0, 1)."""
        tau = np.array(np.broadcast_to(np.asarray(command, dtype=float), (self.n,)))
        if not np.all(np.isfinite(tau)):
            raise ArmloopError(f"controller returned a non-finite torque: {tau}")
        if self.saturate:
            lim = np.array(self.torque_limit)
            tau = np.clip(tau, -lim, lim)
        if self.supply_limit > 0:
            demand = float(np.abs(tau).sum())
            if demand > self.supply_limit:
                tau = tau * min(1.0, max(0.0, 1.0 - self.supply_sag * (demand - self.supply_limit)))
        return tau

    # -- integration ---------------------------------------------------------------------

    def _forces(self, pos, vel, tau, h, dist):
        """Generalised non-friction force r (N·m) and the transmission torques."""
        n, lo = self.n, self.lo
        if not self.split:
            return [tau[i] - h[i] + dist[i] - self._b[i] * vel[i] for i in range(n)]
        r = [0.0] * (2 * n)
        bh, k, c = self._bh, self._k, self._c
        for i in range(n):
            d = pos[i] - pos[lo + i]
            b = bh[i]
            if d > b:
                tt = k[i] * (d - b) + c[i] * (vel[i] - vel[lo + i])
            elif d < -b:
                tt = k[i] * (d + b) + c[i] * (vel[i] - vel[lo + i])
            elif b == 0.0:
                tt = c[i] * (vel[i] - vel[lo + i])
            else:
                tt = 0.0
            r[i] = tau[i] - tt - self._b[i] * vel[i]
            r[lo + i] = tt - h[i] + dist[i]
        return r

    def _friction(self, vel, r):
        """Subtract the kinetic (Stribeck) friction of slipping dry coordinates from r."""
        if not self._any_dry:
            return r
        for i in range(self.n):
            if self._dry[i] and not self._stuck[i]:
                v = vel[i]
                fc, fs = self._fc[i], self._fs[i]
                f = fc if fs == fc else fc + (fs - fc) * math.exp(-(v / self._vs[i]) ** 2)
                r[i] -= self._dir[i] * f
        return r

    def _mass(self, m_link):
        if not self.split:
            return m_link
        n = self.n
        mg = [[0.0] * (2 * n) for _ in range(2 * n)]
        for i in range(n):
            mg[i][i] = self._jm[i]
            for j in range(n):
                mg[n + i][n + j] = m_link[i][j] - (self._jm[i] if i == j else 0.0)
        return mg

    def _free_inverse(self, mg):
        """Inverse of the free block of M, embedded in a full-size matrix (stuck rows 0);
        cached per stuck pattern while M is held."""
        key = tuple(self._stuck)
        hit = self._inv_cache.get(key)
        if hit is not None:
            return hit
        nn = len(mg)
        free = [i for i, s in enumerate(self._stuck) if not s]
        inv = [[0.0] * nn for _ in range(nn)]
        if free:
            sub = _inverse([[mg[i][j] for j in free] for i in free])
            for a, i in enumerate(free):
                for b, j in enumerate(free):
                    inv[i][j] = sub[a][b]
        self._inv_cache[key] = inv
        return inv

    def acceleration(self, tau, disturbance=None) -> np.ndarray:
        """Accelerations (rad/s²) of every coordinate (motors first if split, then links)
        at the current state under applied torque ``tau``, every coordinate slipping
        (dry friction opposing the current velocity), rigid terms at the current state."""
        n, lo = self.n, self.lo
        ql, vl = self.pos[lo:lo + n], self.vel[lo:lo + n]
        m_link, hv = self.rigid.evaluate(ql, vl)
        mg = self._mass(m_link)
        dist = [0.0] * n if disturbance is None else [float(x) for x in disturbance]
        saved = self._stuck[:], self._dir[:]
        self._stuck = [False] * len(self.pos)
        self._dir = [math.copysign(1.0, v) if v else 0.0 for v in self.vel[:n]]
        r = self._friction(self.vel, self._forces(self.pos, self.vel, [float(x) for x in tau],
                                                  hv, dist))
        self._stuck, self._dir = saved
        return np.linalg.solve(np.array(mg), np.array(r))

    def advance(self, tau, steps: int, disturbance=None, blocked=None, log=None) -> None:
        """Integrate ``steps`` internal steps with the applied joint torque ``tau`` held
        (N·m, already through :meth:`applied_torque`). ``disturbance``: external link
        torque (N·m, held); ``blocked``: per joint, True holds the link still (an obstacle).
        ``log``: a list receiving (link angles, link velocities) after every step."""
        n, lo, hstep = self.n, self.lo, self.h
        tau = [float(x) for x in tau]
        dist = [0.0] * n if disturbance is None else [float(x) for x in disturbance]
        blk = [False] * n if blocked is None else [bool(x) for x in blocked]
        nn = len(self.pos)
        half = 0.5 * hstep
        s6 = hstep / 6.0
        stops = self._stops
        moded = self._any_dry or any(blk) or bool(stops)
        if not moded:
            self._stuck = [False] * nn
        for _ in range(steps):
            pos, vel = self.pos, self.vel
            if self._since_rigid == 0:
                # Rigid-body terms at the predicted middle of the hold interval.
                ql = pos[lo:lo + n]
                vl = vel[lo:lo + n]
                al = self._acc_link
                hh = 0.5 * self.rigid_every * hstep
                m_link, self._hv = self.rigid.evaluate(
                    [ql[i] + hh * vl[i] for i in range(n)],
                    [vl[i] + hh * al[i] for i in range(n)])
                self._mg = self._mass(m_link)
                self._inv_cache = {}
            self._since_rigid = (self._since_rigid + 1) % self.rigid_every
            mg, hv = self._mg, self._hv
            stuck = self._stuck
            if not moded:
                inv = self._free_inverse(mg)  # nothing can stick: every coordinate free
            else:
                # Modes: blocked links and dry coordinates at rest start the step stuck.
                for i in range(nn):
                    stuck[i] = False
                for i in range(n):
                    if blk[i]:
                        stuck[lo + i] = True
                        vel[lo + i] = 0.0
                    if self._dry[i]:
                        if vel[i] == 0.0:
                            stuck[i] = True
                        else:
                            self._dir[i] = 1.0 if vel[i] > 0 else -1.0
                # A link on its stop, at rest or moving into it, starts the step held there.
                at_stop = {}
                for c, angle, side in stops:
                    if not blk[c - lo] and (pos[c] - angle) * side >= 0.0 \
                            and vel[c] * side >= 0.0:
                        pos[c] = angle
                        vel[c] = 0.0
                        stuck[c] = True
                        at_stop[c] = side
                inv = self._free_inverse(mg)
                # a blocked link is held whatever the torque: never a candidate to slip
                cand = [i for i in range(n) if self._dry[i] and stuck[i]
                        and not (lo == 0 and blk[i])]
                cand += [c for c in at_stop if c not in cand]
                if cand:
                    r = self._friction(vel, self._forces(pos, vel, tau, hv, dist))
                    acc = [sum(map(mul, row, r)) for row in inv]
                    released = False
                    for i in cand:
                        # the torque the holder (friction, stop) must take to keep i still
                        hold = r[i] - sum(map(mul, mg[i], acc))
                        side = at_stop.get(i, 0)
                        if side and hold * side >= 0.0:
                            continue  # pushed into its stop: the stop holds it
                        dry = i < n and self._dry[i] and vel[i] == 0.0
                        if dry and abs(hold) <= self._fs[i]:
                            continue  # friction holds it
                        stuck[i] = False
                        if dry:
                            self._dir[i] = 1.0 if hold > 0 else -1.0
                        released = True
                    if released:
                        inv = self._free_inverse(mg)

            def accel(p, v, inv=inv, hv=hv):
                r = self._friction(v, self._forces(p, v, tau, hv, dist))
                return [sum(map(mul, row, r)) for row in inv]

            a1 = accel(pos, vel)
            p2 = [x + half * v for x, v in zip(pos, vel, strict=True)]
            v2 = [v + half * a for v, a in zip(vel, a1, strict=True)]
            a2 = accel(p2, v2)
            p3 = [x + half * v for x, v in zip(pos, v2, strict=True)]
            v3 = [v + half * a for v, a in zip(vel, a2, strict=True)]
            a3 = accel(p3, v3)
            p4 = [x + hstep * v for x, v in zip(pos, v3, strict=True)]
            v4 = [v + hstep * a for v, a in zip(vel, a3, strict=True)]
            a4 = accel(p4, v4)
            new_pos = [x + s6 * (va + 2.0 * (vb + vc) + vd)
                       for x, va, vb, vc, vd in zip(pos, vel, v2, v3, v4, strict=True)]
            new_vel = [v + s6 * (aa + 2.0 * (ab + ac) + ad)
                       for v, aa, ab, ac, ad in zip(vel, a1, a2, a3, a4, strict=True)]
            for i in range(n):
                if self._dry[i] and not stuck[i] and new_vel[i] * self._dir[i] < 0.0:
                    new_vel[i] = 0.0  # crossed zero inside the step: friction holds it there
            hit = []
            for c, angle, side in stops:
                if not stuck[c] and (new_pos[c] - angle) * side > 0.0:
                    # Reached the stop inside the step: end on it, and an inelastic impact
                    # there takes the link's velocity into the stop to 0. The impulse p on
                    # coordinate c changes every free velocity by M⁻¹·e_c·p (the coupled
                    # links feel it); p = −v_c / (M⁻¹)_cc.
                    new_pos[c] = angle
                    if new_vel[c] * side > 0.0:
                        p = -new_vel[c] / inv[c][c]
                        new_vel = [v + row[c] * p for v, row in zip(new_vel, inv, strict=True)]
                        new_vel[c] = 0.0
                    hit.append(c)
            self.pos, self.vel = new_pos, new_vel
            self._acc_link = a1[lo:lo + n]
            for c in hit:
                self._acc_link[c - lo] = 0.0  # held from here: no acceleration to predict
            if log is not None:
                log.append((new_pos[lo:lo + n], new_vel[lo:lo + n]))
