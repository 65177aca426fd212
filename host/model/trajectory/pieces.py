"""Polynomial pieces: the one trajectory representation the firmware evaluates.

A trajectory is a sequence of :class:`FloatPiece` s. Each piece has a duration (s) and, per
joint, polynomial coefficients in *local* time τ ∈ [0, duration] (s), ascending powers:
``q_j(τ) = Σ_k coeffs[j, k] · τ**k`` (rad). Every piece starts from absolute values,
so evaluating the pieces one after another never accumulates drift.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from math import comb

import numpy as np


@dataclass(frozen=True)
class Samples:
    """A trajectory sampled at times ``t`` (s): arrays of shape (len(t), n_joints)."""

    t: np.ndarray
    q: np.ndarray  # rad
    qd: np.ndarray  # rad/s
    qdd: np.ndarray  # rad/s²
    qddd: np.ndarray  # rad/s³


@dataclass(frozen=True)
class FloatPiece:
    """One polynomial piece: ``duration`` in s, ``coeffs`` shape (n_joints, degree + 1)."""

    duration: float
    coeffs: np.ndarray

    @property
    def degree(self) -> int:
        return self.coeffs.shape[1] - 1

    def end_values(self) -> np.ndarray:
        """Position of every joint at the end of the piece (rad)."""
        return polyval_derivs(self.coeffs, np.array([self.duration]), 0)[:, 0]


def polyval_derivs(coeffs: np.ndarray, tau: np.ndarray, order: int) -> np.ndarray:
    """Evaluate the ``order``-th derivative of ascending-power polynomials.

    ``coeffs`` (n, d+1), ``tau`` (m,) → (n, m). Horner's rule, vectorised over both axes.
    """
    coeffs = np.asarray(coeffs, dtype=float)
    n, d1 = coeffs.shape
    if order >= d1:
        return np.zeros((n, tau.size))
    k = np.arange(order, d1)
    # derivative factors k!/(k-order)!
    fac = np.ones(k.size)
    for i in range(order):
        fac = fac * (k - i)
    c = coeffs[:, order:] * fac
    out = np.repeat(c[:, -1:], tau.size, axis=1)
    for j in range(c.shape[1] - 2, -1, -1):
        out = out * tau[None, :] + c[:, j : j + 1]
    return out


def shift_polynomial(coeffs: np.ndarray, s: float) -> np.ndarray:
    """Coefficients of ``p(τ + s)`` given those of ``p(τ)`` (ascending; last axis)."""
    coeffs = np.asarray(coeffs, dtype=float)
    d1 = coeffs.shape[-1]
    out = np.zeros_like(coeffs)
    for k in range(d1):
        for i in range(k + 1):
            out[..., i] += coeffs[..., k] * comb(k, i) * s ** (k - i)
    return out


def pad_degree(coeffs: np.ndarray, degree: int) -> np.ndarray:
    """Pad ascending coefficients with zeros to ``degree``."""
    coeffs = np.atleast_2d(np.asarray(coeffs, dtype=float))
    extra = degree + 1 - coeffs.shape[1]
    if extra < 0:
        raise ValueError(f"cannot lower degree {coeffs.shape[1] - 1} to {degree}")
    return np.pad(coeffs, ((0, 0), (0, extra)))


class PiecewisePolynomial:
    """A multi-joint trajectory made of consecutive :class:`FloatPiece` s, starting at t = 0."""

    def __init__(self, pieces: Sequence[FloatPiece]) -> None:
        if not pieces:
            raise ValueError("a trajectory needs at least one piece")
        n = pieces[0].coeffs.shape[0]
        degree = max(p.degree for p in pieces)
        self.pieces: list[FloatPiece] = [
            FloatPiece(float(p.duration), pad_degree(p.coeffs, degree)) for p in pieces
        ]
        if any(p.coeffs.shape[0] != n for p in self.pieces):
            raise ValueError("all pieces must have the same number of joints")
        if any(p.duration < 0 for p in self.pieces):
            raise ValueError("piece durations must be >= 0")
        self.n_joints = n
        self.degree = degree
        self.breaks = np.concatenate([[0.0], np.cumsum([p.duration for p in self.pieces])])

    @property
    def duration(self) -> float:
        return float(self.breaks[-1])

    def sample(self, t: np.ndarray | Sequence[float] | float) -> Samples:
        """Position and its first three derivatives at times ``t`` (clamped to the span)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        tc = np.clip(t, 0.0, self.duration)
        idx = np.clip(np.searchsorted(self.breaks, tc, side="right") - 1, 0, len(self.pieces) - 1)
        out = [np.zeros((t.size, self.n_joints)) for _ in range(4)]
        for i in np.unique(idx):
            sel = idx == i
            tau = tc[sel] - self.breaks[i]
            for order in range(4):
                out[order][sel] = polyval_derivs(self.pieces[i].coeffs, tau, order).T
        # Outside the span the trajectory is at rest at its end values.
        outside = (t < 0.0) | (t > self.duration)
        for order in range(1, 4):
            out[order][outside] = 0.0
        return Samples(t, *out)

    @staticmethod
    def concatenate(parts: Sequence[PiecewisePolynomial]) -> PiecewisePolynomial:
        return PiecewisePolynomial([p for part in parts for p in part.pieces])


def stretch_trajectory(pp: PiecewisePolynomial, s: float) -> PiecewisePolynomial:
    """``q(t / s)``: the same path ``s`` times slower (every piece ``s`` times longer)."""
    k = np.arange(pp.degree + 1)
    return PiecewisePolynomial([FloatPiece(p.duration * s, p.coeffs / s**k)
                                for p in pp.pieces])
