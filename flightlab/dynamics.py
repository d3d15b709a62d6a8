"""The one model of the agents' dynamics, shared by the simulator, the CBF filter and the shield.

Each agent is a unicycle with state ``(x_m, y_m, theta_rad)`` and action ``(v_m_s, omega_rad_s)``:

    x' = v cos(theta),   y' = v sin(theta),   theta' = omega

which is control affine, ``x' = f(x) + g(x) u`` with ``f = 0``. The joint state of N agents is the
concatenation ``[x1, y1, th1, x2, ...]`` (shape ``(3N,)``) or, equivalently, an ``(N, 3)`` array;
the joint action is ``[v1, w1, v2, w2, ...]`` or ``(N, 2)``.

The discrete step integrates a constant action over ``dt`` exactly (the arc of a circle), so the
simulator and the predictive shield agree to rounding, whatever the rate.

Example::

    >>> import numpy as np
    >>> x = np.array([[0.0, 0.0, 0.0]])
    >>> step(x, np.array([[1.0, 0.0]]), 0.1)
    array([[0.1, 0. , 0. ]])
"""

from __future__ import annotations

import math

import numpy as np

STATE_DIM = 3
ACTION_DIM = 2

# Below this |omega * dt| the arc formulas lose precision; a 2nd-order series takes over.
_SMALL_TURN = 1e-6


def f(x: np.ndarray) -> np.ndarray:
    """Drift of the joint state ``(..., N, 3)``: zero for unicycles (same shape as ``x``)."""
    return np.zeros_like(x)


def g(x: np.ndarray) -> np.ndarray:
    """Input matrix per agent, shape ``(..., N, 3, 2)``: column 0 is ``v``, column 1 is ``omega``."""
    x = np.asarray(x, dtype=float)
    out = np.zeros(x.shape[:-1] + (STATE_DIM, ACTION_DIM))
    out[..., 0, 0] = np.cos(x[..., 2])
    out[..., 1, 0] = np.sin(x[..., 2])
    out[..., 2, 1] = 1.0
    return out


def lie_derivatives(dh: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(L_f h, L_g h)`` of rows whose state gradients ``dh`` are ``(..., m, N, 3)`` at joint
    states ``x`` ``(..., N, 3)``: ``(..., m)`` and ``(..., m, N, 2)``.

    ``dh f(x)`` and ``dh g(x)`` written out for the unicycle (``f = 0``; ``g``'s columns are
    ``(cos th, sin th, 0)`` and ``(0, 0, 1)``): the batched CBF filter's fast path, tested against
    the products with :func:`f` and :func:`g`.
    """
    th = np.asarray(x, dtype=float)[..., None, :, 2]  # (..., 1, N): broadcast over the rows
    lg = np.empty(dh.shape[:-1] + (ACTION_DIM,))
    lg[..., 0] = dh[..., 0] * np.cos(th) + dh[..., 1] * np.sin(th)
    lg[..., 1] = dh[..., 2]
    return np.zeros(dh.shape[:-2]), lg


def xdot(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``f(x) + g(x) u`` for states ``(..., N, 3)`` and actions ``(..., N, 2)``."""
    return f(x) + np.einsum("...ij,...j->...i", g(x), u)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles (rad) into ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def step(x: np.ndarray, u: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
    """Integrate a constant action over ``dt`` seconds, exactly.

    Works on any leading shape: ``x`` is ``(..., 3)`` and ``u`` is ``(..., 2)`` (broadcast);
    ``dt`` is a scalar or an array broadcastable to the leading shape. Returns a new array;
    heading is wrapped into ``[-pi, pi)``.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    th = x[..., 2]
    v = u[..., 0]
    w = u[..., 1]
    dth = w * dt
    small = np.abs(dth) < _SMALL_TURN
    # sin(th + dth) - sin(th) = 2 cos(th + dth/2) sin(dth/2), and likewise for cos; the ratio
    # sin(dth/2)/(dth/2) tends to 1 - dth^2/24 for small turns.
    half = 0.5 * dth
    sinc = np.where(small, 1.0 - dth * dth / 24.0, np.sin(half) / np.where(small, 1.0, half))
    dist = v * dt * sinc
    mid = th + half
    out = np.empty(np.broadcast_shapes(x.shape, u.shape[:-1] + (3,), np.shape(dth) + (3,)))
    out[..., 0] = x[..., 0] + dist * np.cos(mid)
    out[..., 1] = x[..., 1] + dist * np.sin(mid)
    out[..., 2] = wrap_angle(th + dth)
    return out


def rollout(x: np.ndarray, u: np.ndarray, dt: float, horizon: int) -> np.ndarray:
    """States after 1..``horizon`` steps of ``dt`` holding the action ``u``: ``(H, ...)``.

    A constant action traces the same arc whatever the step, so step k is one exact step of
    ``k * dt`` from ``x``: the whole horizon is one vectorised evaluation, equal to repeated
    :func:`step` calls up to rounding (tested).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    lead = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    k = np.arange(1, horizon + 1, dtype=float).reshape((horizon,) + (1,) * len(lead))
    return step(x, u, k * dt)


def step_reference(
    x_m: float, y_m: float, th_rad: float, v_m_s: float, w_rad_s: float, dt_s: float
) -> tuple[float, float, float]:
    """Scalar transcription of :func:`step` for one agent, used to test the vectorised path."""
    if abs(w_rad_s * dt_s) < _SMALL_TURN:
        # Straight line with the mid-point heading (the limit of the arc).
        mid = th_rad + 0.5 * w_rad_s * dt_s
        dist = v_m_s * dt_s * (1.0 - (w_rad_s * dt_s) ** 2 / 24.0)
        nx, ny = x_m + dist * math.cos(mid), y_m + dist * math.sin(mid)
    else:
        r = v_m_s / w_rad_s
        nth = th_rad + w_rad_s * dt_s
        nx = x_m + r * (math.sin(nth) - math.sin(th_rad))
        ny = y_m - r * (math.cos(nth) - math.cos(th_rad))
    th = (th_rad + w_rad_s * dt_s + math.pi) % (2.0 * math.pi) - math.pi
    return nx, ny, th
