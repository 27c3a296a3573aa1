"""Unscrewing order: a short open tool path through all screws (nearest neighbour, then 2-opt).

The cost of going from screw i to screw j is the straight distance between their positions (m)
plus ``turn_cost_m_per_rad`` times the angle between their axes (rad): turning the tool to a new
approach direction takes time and is what the wrist is slowest at.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# Default weight of an approach-direction change, m of travel per rad (90 deg ~ 0.31 m).
DEFAULT_TURN_COST_M_PER_RAD = 0.2


def cost_matrix(
    positions_m: ArrayLike, axes: ArrayLike, turn_cost_m_per_rad: float = DEFAULT_TURN_COST_M_PER_RAD
) -> FloatArray:
    """[N, N] symmetric cost: distance (m) + turn_cost_m_per_rad * angle between axes (rad)."""
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    a = np.asarray(axes, dtype=float).reshape(-1, 3)
    if len(p) != len(a):
        raise ValueError(f"cost_matrix: {len(p)} positions but {len(a)} axes")
    if turn_cost_m_per_rad < 0:
        raise ValueError(f"turn_cost_m_per_rad must be >= 0, got {turn_cost_m_per_rad}")
    norms = np.linalg.norm(a, axis=1, keepdims=True)
    a = a / np.where(norms > 0, norms, 1.0)
    dist = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    angle = np.arccos(np.clip(a @ a.T, -1.0, 1.0))
    return dist + turn_cost_m_per_rad * angle


def path_cost(order: list[int], cost: FloatArray) -> float:
    """Cost of the open path visiting ``order`` in turn."""
    return float(sum(cost[order[k], order[k + 1]] for k in range(len(order) - 1)))


def tour_length_and_cost(
    positions_m: ArrayLike, axes: ArrayLike, order: list[int], turn_cost_m_per_rad: float = DEFAULT_TURN_COST_M_PER_RAD
) -> tuple[float, float]:
    """Length (m) and cost (``cost_matrix``'s, m-equivalent) of the open path visiting ``order`` in turn."""
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    length = float(sum(np.linalg.norm(p[order[k + 1]] - p[order[k]]) for k in range(len(order) - 1)))
    return length, path_cost(order, cost_matrix(p, axes, turn_cost_m_per_rad))


def nearest_neighbour(cost: FloatArray, start: int = 0) -> list[int]:
    """Greedy open path from ``start``: always go to the cheapest unvisited screw."""
    n = len(cost)
    if n == 0:
        return []
    if not 0 <= start < n:
        raise ValueError(f"nearest_neighbour: start {start} not in 0..{n - 1}")
    order = [start]
    left = np.ones(n, dtype=bool)
    left[start] = False
    while left.any():
        candidates = np.flatnonzero(left)  # (an argmin over the whole row could pick a visited screw)
        nxt = int(candidates[np.argmin(cost[order[-1], candidates])])
        order.append(nxt)
        left[nxt] = False
    return order


def two_opt(order: list[int], cost: FloatArray, max_rounds: int = 50) -> list[int]:
    """Improve an open path by reversing segments while that lowers the cost; the first stop is kept."""
    route = list(order)
    n = len(route)
    for _ in range(max_rounds):
        improved = False
        for i in range(1, n - 1):
            for j in range(i + 1, n):
                a, b = route[i - 1], route[i]
                c = route[j]
                d = route[j + 1] if j + 1 < n else None
                before = cost[a, b] + (cost[c, d] if d is not None else 0.0)
                after = cost[a, c] + (cost[b, d] if d is not None else 0.0)
                if after < before - 1e-12:
                    route[i : j + 1] = route[i : j + 1][::-1]
                    improved = True
        if not improved:
            break
    return route


def plan_order(
    positions_m: ArrayLike,
    axes: ArrayLike,
    start_position_m: ArrayLike | None = None,
    turn_cost_m_per_rad: float = DEFAULT_TURN_COST_M_PER_RAD,
) -> list[int]:
    """Visiting order of the screws (indices), starting at the screw nearest ``start_position_m`` (m)."""
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    if len(p) == 0:
        return []
    cost = cost_matrix(p, axes, turn_cost_m_per_rad)
    start = 0
    if start_position_m is not None:
        start = int(
            np.argmin(np.linalg.norm(p - np.asarray(start_position_m, dtype=float).reshape(3), axis=1))
        )
    return two_opt(nearest_neighbour(cost, start), cost)
