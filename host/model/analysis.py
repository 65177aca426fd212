"""Linear loop analysis of one joint: margins, damping, and what the control period costs.

Each joint is linearised at a pose as the plant

    G(s) = 1 / (J s² + b s + k)

with ``J`` the joint's diagonal entry of the mass matrix (``form="full"``) or the drive
inertia alone (``form="simplified"``, the seed's single-joint model), ``b`` the drive's
viscous friction and ``k`` the gravity stiffness ∂g_i/∂q_i at the pose. The gravity
feedforward is evaluated at the desired pose (host/closed_loop.py, the firmware), so it
does not cancel how gravity changes when the joint deviates: k stays in the loop
(``gravity_stiffness=True``, the default; it would cancel only if the feedforward used
the measured pose). Gravity itself is a constant torque at a pose and does not enter the
loop gain. The simplified form is the seed's single joint: drive inertia, k = 0.

The PID differentiates the measurement, so breaking the loop at the measurement the
controller seen by the loop is ``C(s) = kp + ki/s + kd·s·F(s)``, ``F(s) = 1/(1 + s/ωc)``
the optional derivative low-pass. Sampling is treated two ways, side by side:

* the 1.5-period rule: ``L(s) = C(s) G(s) e^{-1.5 s T}`` (half a period of zero-order
  hold plus one period of computation);
* the exact discrete loop: the plant discretised with a zero-order hold at ``T``, the
  computed output applied ``d·T`` after sampling (0 ≤ d ≤ 1, the modified z-transform,
  here in state-space form), the controller discretised as the firmware runs it.

Frequencies in rad/s, phases in degrees, gains as ratios. See ``docs/analysis.md``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from armloop.host.model.arm import ArmModel
from armloop.host.model.control import derivative_alpha as _alpha
from armloop.host.model.dynamics import gravity_torque, mass_matrix
from armloop.host.model.errors import ArmloopError
from armloop.host.model.plotting import pyplot, save_atomic

DEFAULT_RATES: tuple[float, ...] = (50.0, 100.0, 200.0, 500.0, 1000.0)
PM_WARNING_DEG = 45.0
RULE_PERIODS = 1.5

Loop = Callable[[np.ndarray], np.ndarray]


# ----------------------------------------------------------------------------- seed formulas


def effective_delay(rate_hz: float, periods: float = RULE_PERIODS) -> float:
    """The rule-of-thumb loop delay in s: ``periods`` control periods (ZOH + computation)."""
    if rate_hz <= 0:
        raise ArmloopError(f"control rate must be > 0 Hz, got {rate_hz}")
    return periods / rate_hz


def delay_phase_lag(omega: float, delay: float) -> float:
    """Phase lag in rad that a pure delay of ``delay`` s adds at ``omega`` rad/s."""
    return omega * delay


def damping_ratio(kp: float, kd: float, inertia: float, viscous: float) -> float:
    """ζ = (kd + b) / (2·√(kp·J)) of the PD loop on J s² + b s (∞ when kp = 0)."""
    if kp <= 0:
        return math.inf
    return (kd + viscous) / (2.0 * math.sqrt(kp * inertia))


def predicted_overshoot(zeta: float) -> float:
    """Step overshoot of a second-order system, as a fraction: exp(−πζ/√(1−ζ²)), 0 if ζ ≥ 1."""
    if zeta >= 1.0:
        return 0.0
    if zeta <= 0.0:
        return 1.0
    return math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta * zeta))


# ----------------------------------------------------------------------------- plant, gains


@dataclass(frozen=True)
class LinearPlant:
    """One joint linearised at a pose: J q̈ + b q̇ + k q = τ (kg·m², N·m·s/rad, N·m/rad)."""

    inertia: float
    viscous: float
    stiffness: float = 0.0

    def __post_init__(self) -> None:
        if not self.inertia > 0:
            raise ArmloopError(f"joint inertia must be > 0 kg·m², got {self.inertia}")

    @property
    def a(self) -> np.ndarray:
        J, b, k = self.inertia, self.viscous, self.stiffness
        return np.array([[0.0, 1.0], [-k / J, -b / J]])

    @property
    def b_vec(self) -> np.ndarray:
        return np.array([0.0, 1.0 / self.inertia])

    def response(self, s: np.ndarray) -> np.ndarray:
        """G(s) at complex frequencies s."""
        return 1.0 / (self.inertia * s * s + self.viscous * s + self.stiffness)


@dataclass(frozen=True)
class LoopGains:
    """PID gains as the loop sees them (SI) and the derivative low-pass cutoff (Hz, 0 = off)."""

    kp: float
    ki: float = 0.0
    kd: float = 0.0
    derivative_cutoff_hz: float = 0.0

    def response(self, s: np.ndarray) -> np.ndarray:
        """C(s) = kp + ki/s + kd·s·F(s)."""
        c = self.kp + self.kd * s * _lowpass(s, self.derivative_cutoff_hz)
        if self.ki:
            c = c + self.ki / s
        return c


def _lowpass(s: np.ndarray, cutoff_hz: float) -> np.ndarray | float:
    if cutoff_hz <= 0:
        return 1.0
    return 1.0 / (1.0 + s / (2.0 * math.pi * cutoff_hz))


def derivative_alpha(cutoff_hz: float, dt: float) -> float:
    """Smoothing factor α of the firmware's derivative low-pass (1 = no filter); the same
    number :class:`armloop.host.model.control.PID` uses: d_f[k] = d_f[k−1] + α (d[k] − d_f[k−1])."""

    return float(_alpha(dt, cutoff_hz)[0])


def default_pose(model: ArmModel) -> np.ndarray:
    """All joints at 0 rad (the shoulder horizontal), clipped into the joint limits."""
    return np.clip(np.zeros(model.n), model.q_min, model.q_max)


def linear_plant(model: ArmModel, joint: int, q: np.ndarray | None = None,
                 form: str = "full", gravity_stiffness: bool = True) -> LinearPlant:
    """Linearise joint ``joint`` at pose ``q`` (rad; default :func:`default_pose`).

    ``form="full"``: J = M_ii(q) of the whole arm including the drive's reflected inertia;
    ``form="simplified"``: J = drive inertia, k = 0 (the seed's single-joint model).
    ``gravity_stiffness``: include k = ∂g_i/∂q_i (full form; central difference, h = 1e-6 rad).
    """
    jt = model.joints[joint]
    q = default_pose(model) if q is None else np.asarray(q, dtype=float)
    if form == "simplified":
        inertia = jt.drive.inertia
    elif form == "full":

        inertia = float(mass_matrix(model, q, include_drive=True)[joint, joint])
    else:
        raise ArmloopError(f"plant form must be 'full' or 'simplified', got {form!r}")
    k = 0.0
    if gravity_stiffness and form == "full":

        h = 1e-6
        dq = np.zeros(model.n)
        dq[joint] = h
        k = float((gravity_torque(model, q + dq)[joint] - gravity_torque(model, q - dq)[joint])
                  / (2.0 * h))
    return LinearPlant(inertia, jt.drive.viscous, k)


def joint_gains(model: ArmModel, joint: int) -> LoopGains:
    g = model.joints[joint].gains
    return LoopGains(g.kp, g.ki, g.kd, g.derivative_cutoff_hz)


# ----------------------------------------------------------------------------- discretisation


def expm(m: np.ndarray) -> np.ndarray:
    """Matrix exponential of a small square matrix (scaling and squaring, Taylor order 20)."""
    m = np.asarray(m, dtype=float)
    norm = float(np.max(np.sum(np.abs(m), axis=1))) if m.size else 0.0
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    a = m / (2.0 ** squarings)
    result = np.eye(len(m))
    term = np.eye(len(m))
    for i in range(1, 21):
        term = term @ a / i
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def _phi_gamma(a: np.ndarray, b: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{Aτ}, ∫₀^τ e^{Aσ} dσ B) from one augmented exponential."""
    n = len(a)
    aug = np.zeros((n + 1, n + 1))
    aug[:n, :n] = a
    aug[:n, n] = b
    e = expm(aug * tau)
    return e[:n, :n], e[:n, n]


@dataclass(frozen=True)
class DiscretePlant:
    """ZOH plant with output applied d·T after sampling.

    x[k+1] = Φ x[k] + Γ0 u[k] + Γ1 u[k-1],  y[k] = q[k]: u[k] acts on the last (1−d)·T
    of the period, u[k−1] on the first d·T. G(z) = C (zI − Φ)⁻¹ (Γ0 + Γ1 z⁻¹).
    """

    phi: np.ndarray
    gamma0: np.ndarray
    gamma1: np.ndarray
    dt: float
    delay_fraction: float

    def response(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=complex)
        (p00, p01), (p10, p11) = self.phi
        det = (z - p00) * (z - p11) - p01 * p10
        g = self.gamma0[:, None] + self.gamma1[:, None] / z[None, :]
        # first row of (zI - Φ)^-1 = [z - p11, p01] / det
        return ((z - p11) * g[0] + p01 * g[1]) / det


def discretise(plant: LinearPlant, dt: float, delay_fraction: float = 0.0) -> DiscretePlant:
    """Exact ZOH discretisation with a computation delay of ``delay_fraction``·dt."""
    if not dt > 0:
        raise ArmloopError(f"control period must be > 0 s, got {dt}")
    if not 0.0 <= delay_fraction <= 1.0:
        raise ArmloopError(f"computation delay must be 0 to 1 control period, got "
                           f"{delay_fraction} periods")
    a, b = plant.a, plant.b_vec
    phi, _ = _phi_gamma(a, b, dt)
    late = (1.0 - delay_fraction) * dt
    phi_late, gamma0 = _phi_gamma(a, b, late)
    _, gamma_early = _phi_gamma(a, b, delay_fraction * dt)
    gamma1 = phi_late @ gamma_early
    return DiscretePlant(phi, gamma0, gamma1, dt, delay_fraction)


def sampling_phase_lag(plant: LinearPlant, omega: float, dt: float,
                       delay_fraction: float = 1.0) -> float:
    """Phase (rad) the ZOH and a computation delay of ``delay_fraction``·dt cost the plant at
    ``omega`` rad/s: ∠G(jω) − ∠G_d(e^{jωT}), unwrapped from low frequency. For J s² it is
    (½ + d)·ω·T, exactly when d is 0, ½ or 1 and to O((ωT)³) otherwise."""
    w = np.linspace(omega / 256.0, omega, 256)
    g = plant.response(1j * w)
    gd = discretise(plant, dt, delay_fraction).response(np.exp(1j * w * dt))
    return float(np.unwrap(np.angle(g / gd))[-1])


def zoh_transfer(inertia: float, viscous: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form ZOH equivalent of 1/(J s² + b s): (numerator, denominator) in powers of z,
    highest first.

    b > 0, a = b/J:  G(z) = [(aT − 1 + e^{−aT}) z + (1 − e^{−aT} − aT e^{−aT})]
                           / [J a² (z − 1)(z − e^{−aT})]
    b = 0:           G(z) = T² (z + 1) / [2 J (z − 1)²]
    """
    T, J = dt, inertia
    if viscous == 0.0:
        return np.array([T * T / (2 * J), T * T / (2 * J)]), np.array([1.0, -2.0, 1.0])
    a = viscous / J
    e = math.exp(-a * T)
    aT = a * T
    # 1 - e - aT e cancels badly for small aT: use its series there
    if aT < 1e-3:
        n1 = aT * aT / 2 - aT ** 3 / 6 + aT ** 4 / 24
        n0 = aT * aT / 2 - aT ** 3 / 3 + aT ** 4 / 8
    else:
        n1 = aT - 1 + e
        n0 = 1 - e - aT * e
    k = 1.0 / (J * a * a)
    return np.array([k * n1, k * n0]), np.array([1.0, -(1 + e), e])


@dataclass(frozen=True)
class FirmwarePID:
    """The PID as the firmware computes it each tick (derivative on measurement).

    e[k] = r − y[k]
    I[k] = I[k−1] + e[k]·T              (``integral="backward"``: includes this tick's error)
         = I[k−1] + e[k−1]·T            (``integral="forward"``)
    d[k] = −(y[k] − y[k−1]) / T;  d_f[k] = d_f[k−1] + α (d[k] − d_f[k−1])
    u[k] = kp e[k] + ki I[k] + kd d_f[k]
    """

    gains: LoopGains
    dt: float
    integral: str = "backward"
    alpha: float | None = None  # None: derivative_alpha(cutoff, dt)

    @property
    def alpha_value(self) -> float:
        if self.alpha is not None:
            return self.alpha
        return derivative_alpha(self.gains.derivative_cutoff_hz, self.dt)

    def response(self, z: np.ndarray) -> np.ndarray:
        """C(z) from −y to u."""
        g, T = self.gains, self.dt
        z = np.asarray(z, dtype=complex)
        al = self.alpha_value
        zi = 1.0 / z
        c = g.kp + g.kd * (1.0 - zi) / T * al / (1.0 - (1.0 - al) * zi)
        if g.ki:
            if self.integral == "backward":
                c = c + g.ki * T / (1.0 - zi)
            elif self.integral == "forward":
                c = c + g.ki * T * zi / (1.0 - zi)
            else:
                raise ArmloopError(f"integral form must be 'backward' or 'forward', got "
                                   f"{self.integral!r}")
        return c


# ----------------------------------------------------------------------------- loop gains


def continuous_loop(plant: LinearPlant, gains: LoopGains, delay: float = 0.0) -> Loop:
    """ω ↦ L(jω) = C(jω) G(jω) e^{−jω·delay}."""

    def loop(w: np.ndarray) -> np.ndarray:
        s = 1j * np.asarray(w, dtype=float)
        return gains.response(s) * plant.response(s) * np.exp(-s * delay)

    return loop


def discrete_loop(plant: LinearPlant, gains: LoopGains, dt: float, delay_fraction: float,
                  integral: str = "backward", alpha: float | None = None) -> Loop:
    """ω ↦ L(e^{jωT}) of the sampled loop (ω up to the Nyquist frequency π/T)."""
    dp = discretise(plant, dt, delay_fraction)
    pid = FirmwarePID(gains, dt, integral, alpha)

    def loop(w: np.ndarray) -> np.ndarray:
        z = np.exp(1j * np.asarray(w, dtype=float) * dt)
        return pid.response(z) * dp.response(z)

    return loop


@dataclass(frozen=True)
class Margins:
    """Stability margins read from a loop gain.

    ``crossover``: |L| = 1 (rad/s; nan if |L| never crosses 1); ``phase_margin``: 180° + ∠L
    there (the smallest over all crossovers); ``gain_margin``: 1/|L| at a phase crossover
    (∠L = −180° mod 360°): for a stable loop the smallest value above 1 (the factor by
    which the gain may grow; ∞ if none), for an unstable one the largest below 1;
    ``phase_crossover``: its frequency.
    """

    crossover: float
    phase_margin: float
    gain_margin: float
    phase_crossover: float

    @property
    def gain_margin_db(self) -> float:
        return 20.0 * math.log10(self.gain_margin) if self.gain_margin > 0 else -math.inf

    def as_dict(self) -> dict[str, float | None]:
        """JSON-friendly: non-finite values (no crossover, infinite margin) become None."""
        def f(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {"crossover_rad_s": f(self.crossover), "phase_margin_deg": f(self.phase_margin),
                "gain_margin": f(self.gain_margin), "gain_margin_db": f(self.gain_margin_db),
                "phase_crossover_rad_s": f(self.phase_crossover)}


def _low_freq_phase(n_integrators: int) -> float:
    return -90.0 * n_integrators


def loop_margins(loop: Loop, w_min: float, w_max: float, n_integrators: int,
                 points: int = 4000, stable: bool | None = None,
                 negative_dc: bool = False) -> Margins:
    """Gain/phase crossovers of ``loop`` over [w_min, w_max] rad/s (log grid, then bisection).

    ``n_integrators``: poles at s = 0 of the loop; anchors the phase unwrapping at low
    frequency (−90° each; −180° more for ``negative_dc``, a plant with k < 0, which gravity
    makes open-loop unstable: its margins are then only a reading, the closed-loop poles
    decide). ``stable``: whether the closed loop is stable, if known (else
    taken as phase margin > 0); it decides which phase crossover gives the gain margin.
    """
    w = np.geomspace(w_min, w_max, points)
    values = loop(w)
    mag = np.abs(values)
    phase = np.degrees(np.unwrap(np.angle(values)))
    anchor = _low_freq_phase(n_integrators) - (180.0 if negative_dc else 0.0)
    phase = phase + 360.0 * round((anchor - phase[0]) / 360.0)

    def phase_at(wq: float, w_ref: float, ph_ref: float) -> float:
        rel = loop(np.array([wq]))[0] / loop(np.array([w_ref]))[0]
        return ph_ref + math.degrees(math.atan2(rel.imag, rel.real))

    logmag = np.log(np.where(mag > 0, mag, 1e-300))
    crossings: list[tuple[float, float]] = []
    for i in np.nonzero(np.sign(logmag[:-1]) != np.sign(logmag[1:]))[0]:
        lo, hi = w[i], w[i + 1]
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            lm = math.log(abs(loop(np.array([mid]))[0]))
            if (lm > 0) == (logmag[i] > 0):
                lo = mid
            else:
                hi = mid
        wc = math.sqrt(lo * hi)
        pm = 180.0 + phase_at(wc, w[i], phase[i])
        pm = (pm + 180.0) % 360.0 - 180.0
        crossings.append((wc, pm))
    if crossings:
        wc, pm = min(crossings, key=lambda c: c[1])
    else:
        wc, pm = math.nan, math.inf

    # phase crossovers: the unwrapped phase passes −180° − 360°·m
    level = np.floor((phase + 180.0) / 360.0)
    candidates: list[tuple[float, float]] = []  # (1/|L|, ω)
    for i in np.nonzero(level[:-1] != level[1:])[0]:
        target = 360.0 * max(level[i], level[i + 1]) - 180.0
        lo, hi, ph_lo = w[i], w[i + 1], phase[i]
        for _ in range(60):
            mid = math.sqrt(lo * hi)
            ph = phase_at(mid, w[i], phase[i])
            if (ph - target > 0) == (ph_lo - target > 0):
                lo = mid
            else:
                hi = mid
        wp = math.sqrt(lo * hi)
        candidates.append((1.0 / abs(loop(np.array([wp]))[0]), wp))
    if stable is None:
        stable = pm > 0
    # stable: the smallest factor > 1 that destabilises; unstable: the largest factor < 1
    # (the gain reduction that would restore stability). Crossovers far below the gain
    # crossover (1/|L| ≪ 1, conditionally stable loops) are the lower margin, not reported.
    if stable:
        above = [c for c in candidates if c[0] > 1.0]
        gm, wpc = min(above) if above else (math.inf, math.nan)
    else:
        below = [c for c in candidates if c[0] < 1.0]
        gm, wpc = max(below) if below else (math.nan, math.nan)
    return Margins(float(wc), float(pm), float(gm), float(wpc))


def _n_integrators(plant: LinearPlant, gains: LoopGains) -> int:
    return (1 if plant.stiffness == 0.0 else 0) + (1 if gains.ki else 0)


def _w_min(plant: LinearPlant, gains: LoopGains) -> float:
    corners = [plant.viscous / plant.inertia, math.sqrt(max(gains.kp, 1e-12) / plant.inertia)]
    if gains.ki and gains.kp:
        corners.append(gains.ki / gains.kp)
    if plant.stiffness:
        corners.append(math.sqrt(abs(plant.stiffness) / plant.inertia))
    return max(1e-4, min(c for c in corners if c > 0) / 1000.0)


def continuous_margins(plant: LinearPlant, gains: LoopGains, delay: float = 0.0,
                       w_max: float | None = None) -> Margins:
    """Margins of C(s) G(s) e^{−s·delay}, read up to ``w_max`` rad/s (default 1.5·π/delay)."""
    if w_max is None:
        w_max = 1e5 if delay == 0 else 1.5 * math.pi / delay
    stable = continuous_stable(plant, gains) if delay == 0 else None
    return loop_margins(continuous_loop(plant, gains, delay), _w_min(plant, gains), w_max,
                        _n_integrators(plant, gains), stable=stable,
                        negative_dc=plant.stiffness < 0)


def discrete_margins(plant: LinearPlant, gains: LoopGains, dt: float, delay_fraction: float,
                     integral: str = "backward", alpha: float | None = None) -> Margins:
    """Margins of the sampled loop L(e^{jωT}), read up to just below Nyquist (π/T)."""
    loop = discrete_loop(plant, gains, dt, delay_fraction, integral, alpha)
    w_max = math.pi / dt * (1.0 - 1e-6)
    stable = discrete_stable(plant, gains, dt, delay_fraction, integral, alpha)
    return loop_margins(loop, _w_min(plant, gains), w_max, _n_integrators(plant, gains),
                        points=6000, stable=stable, negative_dc=plant.stiffness < 0)


# ----------------------------------------------------------------------------- stability


def discrete_closed_loop(plant: LinearPlant, gains: LoopGains, dt: float, delay_fraction: float,
                         integral: str = "backward", alpha: float | None = None) -> np.ndarray:
    """State matrix of the sampled closed loop (reference 0).

    State s[k] = [q, q̇, u[k−1], y[k−1], d_f[k−1], I[k−1] (if ki)].
    Its eigenvalues are the closed-loop poles: an independent check of the margins.
    """
    dp = discretise(plant, dt, delay_fraction)
    pid = FirmwarePID(gains, dt, integral, alpha)
    al, T, g = pid.alpha_value, dt, gains
    has_i = bool(g.ki)
    if integral not in ("backward", "forward"):
        raise ArmloopError(f"integral form must be 'backward' or 'forward', got {integral!r}")
    n = 5 + has_i
    X0, U, Y, DF, I_ = 0, 2, 3, 4, 5
    # y[k] = q[k] as a row over the state
    y = np.zeros(n)
    y[X0] = 1.0
    d = (-y + _unit(n, Y)) / T
    df = (1 - al) * _unit(n, DF) + al * d
    u = -g.kp * y + g.kd * df
    if has_i:
        if integral == "forward":  # e[k-1] = -y[k-1]
            i_new = _unit(n, I_) - T * _unit(n, Y)
        else:
            i_new = _unit(n, I_) - T * y
        u = u + g.ki * i_new
    m = np.zeros((n, n))
    m[0:2, 0:2] = dp.phi
    m[0:2] += np.outer(dp.gamma1, _unit(n, U)) + np.outer(dp.gamma0, u)
    m[U] = u
    m[Y] = y
    m[DF] = df
    if has_i:
        m[I_] = i_new
    return m


def _unit(n: int, i: int) -> np.ndarray:
    v = np.zeros(n)
    v[i] = 1.0
    return v


def discrete_stable(plant: LinearPlant, gains: LoopGains, dt: float, delay_fraction: float,
                    integral: str = "backward", alpha: float | None = None) -> bool:
    """True if every closed-loop pole of the sampled loop lies inside the unit circle."""
    m = discrete_closed_loop(plant, gains, dt, delay_fraction, integral, alpha)
    return bool(np.max(np.abs(np.linalg.eigvals(m))) < 1.0 - 1e-9)


def continuous_stable(plant: LinearPlant, gains: LoopGains) -> bool:
    """True if the delay-free continuous closed loop has all poles in the left half-plane."""
    J, b, k = plant.inertia, plant.viscous, plant.stiffness
    p = np.array([1.0])  # derivative filter denominator 1 + s/ωc, highest power first
    if gains.derivative_cutoff_hz > 0:
        p = np.array([1.0 / (2 * math.pi * gains.derivative_cutoff_hz), 1.0])
    # C = Nc / Dc with Nc = (kp p + kd s) s + ki p, Dc = s p  (without the s when ki = 0)
    nc = np.polyadd(np.polymul(p, [gains.kp]), [gains.kd, 0.0])
    dc = p
    if gains.ki:
        nc = np.polyadd(np.polymul(nc, [1.0, 0.0]), gains.ki * p)
        dc = np.polymul(p, [1.0, 0.0])
    char = np.polyadd(np.polymul(dc, [J, b, k]), nc)
    return bool(np.all(np.roots(char).real < 0))


def critical_gain(plant: LinearPlant, dt: float, delay_fraction: float) -> tuple[float, float]:
    """Kp at which the P-only sampled loop loses stability, and the frequency it then
    oscillates at (rad/s): 1/|G(e^{jωT})| where ∠G = −180°. (inf, nan) if never."""
    m = discrete_margins(plant, LoopGains(kp=1.0), dt, delay_fraction)
    return m.gain_margin, m.phase_crossover


# ----------------------------------------------------------------------------- the table


@dataclass(frozen=True)
class RateRow:
    """The loop of one joint at one control rate."""

    rate_hz: float
    dt: float
    delay_fraction: float  # computation delay, in control periods
    rule: Margins  # continuous loop with the 1.5-period delay
    discrete: Margins  # exact sampled loop
    discrete_stable: bool  # from the closed-loop poles
    rule_lag_at_crossover: float  # deg, 1.5·T·ω_c of the delay-free loop

    @property
    def warning(self) -> str | None:
        pm = self.discrete.phase_margin
        if not self.discrete_stable:
            return f"{self.rate_hz:g} Hz: the sampled loop is unstable"
        if pm < PM_WARNING_DEG:
            return (f"{self.rate_hz:g} Hz: phase margin {pm:.1f}° is below "
                    f"{PM_WARNING_DEG:.0f}°")
        return None


@dataclass(frozen=True)
class JointAnalysis:
    """Everything :func:`analyze` says about one joint."""

    joint: str
    pose: tuple[float, ...]
    form: str
    plant: LinearPlant
    gains: LoopGains
    zeta: float
    overshoot: float  # fraction
    natural_frequency: float  # rad/s, √(kp/J)
    continuous: Margins  # no delay
    continuous_stable: bool
    rows: tuple[RateRow, ...] = field(default=())
    integral: str = "backward"

    @property
    def warnings(self) -> list[str]:
        out = [f"joint '{self.joint}': {r.warning}" for r in self.rows if r.warning]
        if not self.continuous_stable:
            out.insert(0, f"joint '{self.joint}': unstable even without delay")
        return out


def rate_row(plant: LinearPlant, gains: LoopGains, rate_hz: float, delay_fraction: float,
             integral: str = "backward", wc_nodelay: float = math.nan) -> RateRow:
    """One line of the rate table."""
    if rate_hz <= 0:
        raise ArmloopError(f"control rate must be > 0 Hz, got {rate_hz}")
    T = 1.0 / rate_hz
    rule = continuous_margins(plant, gains, effective_delay(rate_hz))
    disc = discrete_margins(plant, gains, T, delay_fraction, integral)
    stable = discrete_stable(plant, gains, T, delay_fraction, integral)
    lag = math.degrees(delay_phase_lag(wc_nodelay, effective_delay(rate_hz)))
    return RateRow(rate_hz, T, delay_fraction, rule, disc, stable, lag)


def analyze_joint(model: ArmModel, joint: int, q: np.ndarray | None = None,
                  rates: Sequence[float] = DEFAULT_RATES, form: str = "full",
                  gravity_stiffness: bool = True, delay_fraction: float | None = None,
                  integral: str = "backward") -> JointAnalysis:
    """Linear analysis of one joint at pose ``q`` for each control rate.

    ``delay_fraction``: computation delay in control periods, held at every rate; default
    the model's ``control.computation_delay / control.dt``.
    """
    q = default_pose(model) if q is None else np.asarray(q, dtype=float)
    plant = linear_plant(model, joint, q, form, gravity_stiffness)
    gains = joint_gains(model, joint)
    if delay_fraction is None:
        delay_fraction = model.control.computation_delay / model.control.dt
    zeta = damping_ratio(gains.kp, gains.kd, plant.inertia, plant.viscous)
    cont = continuous_margins(plant, gains)
    rows = tuple(rate_row(plant, gains, r, delay_fraction, integral, cont.crossover)
                 for r in rates)
    return JointAnalysis(
        joint=model.joints[joint].name,
        pose=tuple(float(x) for x in q),
        form=form,
        plant=plant,
        gains=gains,
        zeta=zeta,
        overshoot=predicted_overshoot(zeta),
        natural_frequency=math.sqrt(gains.kp / plant.inertia),
        continuous=cont,
        continuous_stable=continuous_stable(plant, gains),
        rows=rows,
        integral=integral,
    )


def analyze(model: ArmModel, q: np.ndarray | None = None,
            rates: Sequence[float] = DEFAULT_RATES, form: str = "full",
            gravity_stiffness: bool = True, delay_fraction: float | None = None,
            joints: Sequence[int] | None = None, integral: str = "backward"
            ) -> list[JointAnalysis]:
    """:func:`analyze_joint` for every joint (or those in ``joints``)."""
    if q is not None:
        model.check_within_limits(q, "analysis pose")
    idx = range(model.n) if joints is None else joints
    return [analyze_joint(model, i, q, rates, form, gravity_stiffness, delay_fraction, integral)
            for i in idx]


# ----------------------------------------------------------------------------- Bode plot


def bode_plot(analyses: Sequence[JointAnalysis], path: str, points: int = 800) -> None:
    """PNG: |L| (dB) and ∠L (deg) of each joint's continuous loop (with and without the
    1.5-period delay) and of its sampled loop at each analysed rate; margins marked."""

    plt = pyplot()

    if not analyses:
        raise ArmloopError("nothing to plot: no joint analysed")
    fig, axes = plt.subplots(2, len(analyses), figsize=(6.5 * len(analyses), 7.5),
                             squeeze=False, sharex="col")
    for col, ja in enumerate(analyses):
        ax_m, ax_p = axes[0, col], axes[1, col]
        wc = ja.continuous.crossover
        w_lo = wc / 300.0 if math.isfinite(wc) else _w_min(ja.plant, ja.gains) * 10
        w_hi = max(r.rate_hz for r in ja.rows) * math.pi if ja.rows else 1e4
        w = np.geomspace(w_lo, w_hi, points)
        # low-frequency phase anchor (deg), as in loop_margins
        n_int = (_low_freq_phase(_n_integrators(ja.plant, ja.gains))
                 - (180.0 if ja.plant.stiffness < 0 else 0.0))

        def draw(loop: Loop, wq: np.ndarray, label: str, style: dict, margins: Margins,
                 ax_m=ax_m, ax_p=ax_p, n_int=n_int) -> None:
            v = loop(wq)
            ph = np.degrees(np.unwrap(np.angle(v)))
            ph = ph + 360.0 * round((n_int - ph[0]) / 360.0)
            line, = ax_m.semilogx(wq, 20 * np.log10(np.abs(v)), label=label, **style)
            ax_p.semilogx(wq, ph, **{**style, "color": line.get_color()})
            if math.isfinite(margins.crossover):
                ax_p.plot([margins.crossover] * 2, [-180.0, margins.phase_margin - 180.0],
                          color=line.get_color(), lw=2.5)
            if math.isfinite(margins.gain_margin):
                ax_m.plot([margins.phase_crossover] * 2, [0.0, -margins.gain_margin_db],
                          color=line.get_color(), lw=2.5)

        draw(continuous_loop(ja.plant, ja.gains), w,
             f"continuous, PM {ja.continuous.phase_margin:.1f}°", {"color": "k"}, ja.continuous)
        for n, r in enumerate(ja.rows):
            wd = w[w < math.pi / r.dt * 0.999]
            color = plt.cm.tab10(n % 10)
            draw(discrete_loop(ja.plant, ja.gains, r.dt, r.delay_fraction, ja.integral), wd,
                 f"{r.rate_hz:g} Hz sampled, PM {r.discrete.phase_margin:.1f}°",
                 {"color": color}, r.discrete)
            draw(continuous_loop(ja.plant, ja.gains, effective_delay(r.rate_hz)), wd,
                 f"{r.rate_hz:g} Hz 1.5T rule, PM {r.rule.phase_margin:.1f}°",
                 {"ls": ":", "color": color}, r.rule)
        ax_m.axhline(0.0, color="0.5", lw=0.8)
        ax_p.axhline(-180.0, color="0.5", lw=0.8)
        ax_m.set_title(f"joint '{ja.joint}' (J = {ja.plant.inertia:.4g} kg·m², {ja.form})")
        ax_m.set_ylabel("|L| (dB)")
        ax_p.set_ylabel("∠L (deg)")
        ax_p.set_xlabel("ω (rad/s)")
        ax_p.set_ylim(-400, 0)
        ax_m.grid(True, which="both", alpha=0.3)
        ax_p.grid(True, which="both", alpha=0.3)
        ax_m.legend(fontsize=7, loc="lower left")
    fig.suptitle("loop gain L = C·G: margins marked (thick bars)")
    fig.tight_layout()
    save_atomic(fig, path)
