"""Actions at the learner's edge: exploration noise, and the map between the learner's
``[-1, 1]^(2N)`` and the mission's bounds ``(N, 2)``.

Example::

    noise = ExplorationNoise(0.1, 0.0, (n_envs, act_dim), rng)
    a = np.clip(actor(obs) + noise.sample(), -1.0, 1.0)
    u = to_action(a, low, high)  # (n_envs, N, 2), within the bounds
"""

from __future__ import annotations

import math

import numpy as np


class ExplorationNoise:
    """TD3's Gaussian exploration noise of std ``sigma``, independent per step (``rho`` 0) or an
    AR(1) (Ornstein-Uhlenbeck) process ``n_t = rho n_(t-1) + sqrt(1 - rho^2) sigma eps_t`` that
    starts stationary, so every step's noise has std ``sigma`` and neighbouring steps correlate
    by ``rho`` (deviations last about ``1 / (1 - rho)`` steps). One per flight of ``shape``
    ``(n_envs, act_dim)``; with ``rho`` 0 it draws from ``rng`` as ``rng.normal(0, sigma)``
    per step."""

    def __init__(
        self, sigma: float, rho: float, shape: tuple[int, ...], rng: np.random.Generator
    ) -> None:
        self.sigma, self.rho, self.shape, self.rng = float(sigma), float(rho), shape, rng
        self._n = rng.normal(0.0, sigma, shape) if rho > 0 else None

    def sample(self) -> np.ndarray:
        """The next step's noise, ``shape``."""
        eps = self.rng.normal(0.0, self.sigma, self.shape)
        if self._n is None:
            return eps
        self._n = self.rho * self._n + math.sqrt(1.0 - self.rho**2) * eps
        return self._n


def to_action(a: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map actions in [-1, 1] ``(..., 2N)`` to the bounds ``(..., N, 2)``."""
    a = np.asarray(a)
    u = a.reshape(a.shape[:-1] + (-1, 2))
    return low + (np.clip(u, -1.0, 1.0) + 1.0) * 0.5 * (high - low)


def from_action(u: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Map actions ``(..., N, 2)`` within the bounds to [-1, 1] ``(..., 2N)``."""
    u = np.asarray(u)
    a = 2.0 * (u - low) / (high - low) - 1.0
    return a.reshape(u.shape[:-2] + (-1,))
