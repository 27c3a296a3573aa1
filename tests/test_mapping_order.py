"""Unscrewing order: a valid permutation, never longer than nearest neighbour, approach changes cost."""

import numpy as np
import pytest

from activescrew.mapping.order import cost_matrix, nearest_neighbour, path_cost, plan_order, two_opt


def test_order_is_a_permutation_no_longer_than_nearest_neighbour():
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 40):
        p = rng.uniform(-0.4, 0.4, (n, 3))
        axes = np.tile([0.0, 0.0, 1.0], (n, 1))
        cost = cost_matrix(p, axes)
        order = plan_order(p, axes, start_position_m=p[0])
        assert sorted(order) == list(range(n))
        assert order[0] == 0
        assert path_cost(order, cost) <= path_cost(nearest_neighbour(cost, 0), cost) + 1e-12


def test_two_opt_removes_a_crossing():
    p = np.array([[0, 0, 0], [1, 1, 0], [1, 0, 0], [0, 1, 0.0]])  # 0 -> 1 -> 2 -> 3 crosses itself
    cost = cost_matrix(p, np.tile([0.0, 0.0, 1.0], (4, 1)))
    better = two_opt([0, 1, 2, 3], cost)
    assert path_cost(better, cost) < path_cost([0, 1, 2, 3], cost)


def test_approach_changes_are_grouped_when_they_cost():
    # two interleaved rows: +z screws on top, +x screws on a side wall right beside them
    top = [[0.0, 0.05 * i, 0.1] for i in range(6)]
    side = [[0.01, 0.05 * i + 0.025, 0.09] for i in range(6)]
    p = np.array(top + side)
    axes = np.array([[0, 0, 1.0]] * 6 + [[1.0, 0, 0]] * 6)
    order = plan_order(p, axes, start_position_m=p[0], turn_cost_m_per_rad=0.5)
    changes = sum((order[k] < 6) != (order[k + 1] < 6) for k in range(len(order) - 1))
    assert changes == 1
    free = plan_order(p, axes, start_position_m=p[0], turn_cost_m_per_rad=0.0)
    assert sum((free[k] < 6) != (free[k + 1] < 6) for k in range(len(free) - 1)) > 1


@pytest.mark.timeout(20)
def test_order_is_a_permutation_also_with_a_screw_at_infinity():
    # from screw 2 every unvisited screw costs inf: the greedy step must still pick an unvisited one
    p = np.array([[0.0, 0.0, 0.0], [np.inf, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]])
    axes = np.tile([0.0, 0.0, 1.0], (4, 1))
    with np.errstate(invalid="ignore"):
        order = plan_order(p, axes, start_position_m=p[0])
    assert sorted(order) == [0, 1, 2, 3] and order[0] == 0
