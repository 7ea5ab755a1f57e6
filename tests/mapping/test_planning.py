"""tofjax.mapping.planning: A* against Dijkstra (scipy's csgraph) and explicit loops."""

import math

import numpy as np
import pytest

from tofjax.mapping import planning
from tofjax.mapping.occupancy import FREE, OCCUPIED, UNSEEN


def _dijkstra_length(blocked, start, goal):
    """Shortest 8-connected length with the same no-corner-cutting rule, by scipy's Dijkstra."""
    from scipy.sparse import lil_matrix
    from scipy.sparse.csgraph import dijkstra

    h, w = blocked.shape
    g = lil_matrix((h * w, h * w))
    for r in range(h):
        for c in range(w):
            if blocked[r, c] and (r, c) != start:
                continue
            for dr, dc, cost in planning._MOVES:
                nr, nc = r + dr, c + dc
                if 0 <= nr < h and 0 <= nc < w and not blocked[nr, nc] and \
                        not (dr and dc and (blocked[r + dr, c] or blocked[r, c + dc])):
                    g[r * w + c, nr * w + nc] = cost
    d = dijkstra(g.tocsr(), indices=start[0] * w + start[1])
    return d[goal[0] * w + goal[1]]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_astar_is_shortest_and_valid(seed):
    rng = np.random.default_rng(seed)
    blocked = rng.uniform(size=(14, 17)) < 0.3
    start, goal = (0, 0), (13, 16)
    blocked[start] = blocked[goal] = False
    path = planning.astar(blocked, start, goal)
    want = _dijkstra_length(blocked, start, goal)
    if not np.isfinite(want):
        assert path is None
        return
    assert path[0] == start and path[-1] == goal
    assert planning.path_length(path) == pytest.approx(want)
    for (r0, c0), (r1, c1) in zip(path[:-1], path[1:]):
        assert max(abs(r1 - r0), abs(c1 - c0)) == 1 and not blocked[r1, c1]
        if r1 != r0 and c1 != c0:
            assert not blocked[r1, c0] and not blocked[r0, c1]
    assert not planning.path_blocked(path, blocked)


def test_astar_walled_off_and_blocked_goal():
    blocked = np.zeros((5, 5), bool)
    blocked[:, 2] = True
    assert planning.astar(blocked, (0, 0), (4, 4)) is None
    assert planning.astar(blocked, (0, 0), (2, 2)) is None
    with pytest.raises(ValueError, match="outside"):
        planning.astar(blocked, (0, 0), (9, 9))


def test_inflate_is_a_disk_and_unknown_stays_free():
    plan = np.full((11, 11), UNSEEN, np.uint8)
    plan[2:4, 2:4] = FREE
    plan[5, 5] = OCCUPIED
    got = planning.inflate(plan, 2)
    want = np.array([[math.hypot(r - 5, c - 5) <= 2 for c in range(11)] for r in range(11)])
    np.testing.assert_array_equal(got, want)
