"""The common contract of every single-joint, rest-to-rest motion profile.

A profile moves one joint from ``q0`` to ``q1`` (rad), starting and ending at rest. It
is a small calculator: build it with a planner, then ask it for

- ``duration`` (s);
- ``sample(t)`` → ``(q, qd, qdd, qddd)``, 1-D arrays in rad, rad/s, rad/s², rad/s³;
  ``t`` is clamped to ``[0, duration]`` and the joint is at rest outside;
- ``pieces()`` → ``[(duration, coeffs), ...]``: consecutive polynomial pieces,
  ``coeffs`` ascending powers of *local* time in s (see
  :mod:`armloop.host.model.trajectory.pieces`).
  Zero-duration phases are omitted, so a zero-length, zero-duration move has none.

Every planner has the signature
``plan(q0, q1, v_max, a_max, j_max=None, duration=None) -> Profile``: ``duration=None``
plans the time-optimal move under the limits; a longer ``duration`` stretches the move
to exactly that time without exceeding any limit; a shorter one raises
:class:`PlanningError`. Planners register themselves by name (:func:`plan_profile`).
"""

from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence

import numpy as np

from armloop.host.model.errors import PlanningError

# A requested duration this close below the optimum (relative) is taken as the optimum:
# it is the same time up to rounding, typically the optimum itself recomputed elsewhere.
DURATION_RTOL = 1e-12

Planner = Callable[..., "Profile"]
PieceList = list[tuple[float, np.ndarray]]

_PLANNERS: dict[str, Planner] = {}
#: The profiles armloop ships (each a module of armloop.host.model.trajectory registering itself).
PROFILE_NAMES = ("trapezoid", "quintic", "scurve")


class Profile(ABC):
    """A planned rest-to-rest move of one joint (rad, s)."""

    name: str = "profile"
    q0: float
    q1: float
    duration: float

    @property
    def distance(self) -> float:
        """Signed length of the move, ``q1 - q0`` (rad)."""
        return self.q1 - self.q0

    @property
    @abstractmethod
    def peak_velocity(self) -> float:
        """Largest |qd| over the move (rad/s)."""

    @property
    @abstractmethod
    def peak_acceleration(self) -> float:
        """Largest |qdd| over the move (rad/s²)."""

    @abstractmethod
    def pieces(self) -> PieceList:
        """Polynomial pieces ``(duration s, ascending coefficients in local time)``."""

    @abstractmethod
    def _sample_span(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(q, qd, qdd, qddd)`` at times already clamped to ``[0, duration]``."""

    def sample(self, t: np.ndarray | Sequence[float] | float) -> tuple[np.ndarray, ...]:
        """Position and its first three derivatives at times ``t`` (s), 1-D arrays."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.duration <= 0.0:
            q = np.full(t.shape, float(self.q0))
            return q, np.zeros(t.shape), np.zeros(t.shape), np.zeros(t.shape)
        q, qd, qdd, qddd = self._sample_span(np.clip(t, 0.0, self.duration))
        before, after = t < 0.0, t > self.duration
        q[before], q[after] = self.q0, self.q1
        for d in (qd, qdd, qddd):
            d[before | after] = 0.0
        return q, qd, qdd, qddd

    def breaks(self) -> np.ndarray:
        """Start of every piece and the end of the last one (s)."""
        return np.concatenate([[0.0], np.cumsum([d for d, _ in self.pieces()])])


class SymmetricProfile(Profile):
    """A rest-to-rest move that accelerates for ``t_acc``, cruises at ``v_peak`` and
    decelerates as the time mirror of its acceleration.

    Subclasses give the acceleration half from rest, :meth:`_accel_half`. Sampling
    evaluates that half forwards from ``q0`` and mirrored back from ``q1``, so the end
    is exact; :meth:`pieces` integrates the phases forwards, independently.
    """

    t_acc: float  # s, duration of the acceleration half (= the deceleration half)
    v_peak: float  # rad/s, magnitude of the cruise velocity

    @abstractmethod
    def _accel_half(self, tau: np.ndarray) -> tuple[np.ndarray, ...]:
        """Magnitudes ``(p, v, a, j)`` at ``tau`` in ``[0, t_acc]`` from rest."""

    @property
    def peak_velocity(self) -> float:
        return self.v_peak

    def _sample_span(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        s = 1.0 if self.q1 >= self.q0 else -1.0
        T = self.duration
        fwd = t <= min(self.t_acc, T / 2.0)
        back = ~fwd & (t >= max(T - self.t_acc, T / 2.0))
        mid = ~(fwd | back)
        q, qd, qdd, qddd = (np.zeros(t.shape) for _ in range(4))
        p, v, a, j = self._accel_half(t[fwd])
        q[fwd], qd[fwd], qdd[fwd], qddd[fwd] = self.q0 + s * p, s * v, s * a, s * j
        p, v, a, j = self._accel_half(T - t[back])
        q[back], qd[back], qdd[back], qddd[back] = self.q1 - s * p, s * v, -s * a, s * j
        p_end = self._accel_half(np.array([self.t_acc]))[0][0]
        q[mid] = self.q0 + s * (p_end + self.v_peak * (t[mid] - self.t_acc))
        qd[mid] = s * self.v_peak
        return q, qd, qdd, qddd


def register_profile(name: str) -> Callable[[Planner], Planner]:
    """Register a planner under ``name`` (used by :func:`plan_profile` and sync)."""

    def register(fn: Planner) -> Planner:
        if name in _PLANNERS and _PLANNERS[name] is not fn:
            raise ValueError(f"profile {name!r} registered twice")
        _PLANNERS[name] = fn
        return fn

    return register


def _load_builtin() -> None:
    for mod in PROFILE_NAMES:
        importlib.import_module(f"armloop.host.model.trajectory.{mod}")


def profile_names() -> list[str]:
    """Names of every registered profile."""
    _load_builtin()
    return sorted(_PLANNERS)


def get_planner(name: str) -> Planner:
    """The planner registered as ``name``; unknown names raise :class:`PlanningError`."""
    _load_builtin()
    try:
        return _PLANNERS[name]
    except KeyError:
        known = ", ".join(sorted(_PLANNERS))
        raise PlanningError(f"unknown profile {name!r} (known: {known})") from None


def plan_profile(
    name: str,
    q0: float,
    q1: float,
    v_max: float,
    a_max: float,
    j_max: float | None = None,
    duration: float | None = None,
) -> Profile:
    """Plan a rest-to-rest move with the profile registered as ``name``."""
    return get_planner(name)(q0, q1, v_max, a_max, j_max=j_max, duration=duration)


# ----------------------------------------------------------------------------- helpers


def check_inputs(
    q0: float,
    q1: float,
    v_max: float,
    a_max: float,
    j_max: float | None = None,
    duration: float | None = None,
    need_jerk: bool = False,
) -> tuple[float, float, float, float, float | None, float | None]:
    """Validate planner inputs, returning them as floats; user errors → PlanningError."""
    values = {"q0": q0, "q1": q1, "v_max": v_max, "a_max": a_max}
    if j_max is not None:
        values["j_max"] = j_max
    if duration is not None:
        values["duration"] = duration
    out: dict[str, float] = {}
    for key, value in values.items():
        try:
            f = float(value)
        except (TypeError, ValueError):
            raise PlanningError(f"{key} must be a number, got {value!r}") from None
        if not math.isfinite(f):
            raise PlanningError(f"{key} must be finite, got {f}")
        out[key] = f
    for key in ("v_max", "a_max", "j_max"):
        if key in out and out[key] <= 0.0:
            raise PlanningError(f"{key} must be > 0, got {out[key]}")
    if need_jerk and "j_max" not in out:
        raise PlanningError("this profile needs a jerk limit j_max")
    if "duration" in out and out["duration"] < 0.0:
        raise PlanningError(f"duration must be >= 0, got {out['duration']}")
    return (out["q0"], out["q1"], out["v_max"], out["a_max"], out.get("j_max"),
            out.get("duration"))


def resolve_duration(t_opt: float, duration: float | None, what: str) -> float | None:
    """The duration to stretch to, or None for the optimum itself.

    Raises :class:`PlanningError` when ``duration`` is shorter than ``t_opt`` (s).
    """
    if duration is None:
        return None
    if duration < t_opt * (1.0 - DURATION_RTOL):
        raise PlanningError(
            f"{what}: requested duration {duration:.9g} s is shorter than the fastest "
            f"possible {t_opt:.9g} s under the limits"
        )
    return None if duration <= t_opt else duration


def integrate_phases(
    q0: float, sign: float, phases: Sequence[tuple[float, float, float]], degree: int
) -> PieceList:
    """Pieces of a move made of constant-jerk phases ``(duration, a_start, jerk)``.

    The phases are given as magnitudes along the direction of motion (``sign`` = ±1);
    position and velocity are carried from phase to phase, each phase's start
    acceleration is given. Zero-duration phases are dropped.
    """
    out: PieceList = []
    p = v = 0.0
    for d, a, j in phases:
        if d <= 0.0:
            continue
        c = np.array([q0 + sign * p, sign * v, sign * a / 2.0, sign * j / 6.0])[: degree + 1]
        out.append((float(d), c))
        p += v * d + a * d * d / 2.0 + j * d**3 / 6.0
        v += a * d + j * d * d / 2.0
    return out
