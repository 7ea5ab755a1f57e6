"""2-D planning on a map's plan (`tofjax.mapping.views.band_plan`): A* on an 8-connected grid,
obstacles inflated by the robot's radius, unknown cells treated as free (optimistic), so a robot
that sees only a few metres commits to routes it later has to leave.

Cells are (row, col) of the plan; lengths in metres are cells x the voxel size.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from tofjax.errors import InputError
from tofjax.mapping.occupancy import OCCUPIED

_MOVES = [(-1, 0, 1.0), (1, 0, 1.0), (0, -1, 1.0), (0, 1, 1.0),
          (-1, -1, math.sqrt(2)), (-1, 1, math.sqrt(2)), (1, -1, math.sqrt(2)), (1, 1, math.sqrt(2))]


def inflate(plan, radius_cells: int) -> np.ndarray:
    """(H,W) bool: cells within radius_cells (Euclidean, in cells) of an occupied cell."""
    from scipy.ndimage import binary_dilation

    occ = np.asarray(plan) == OCCUPIED
    r = int(radius_cells)
    if r <= 0:
        return occ
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    return binary_dilation(occ, structure=(x * x + y * y) <= r * r)


def astar(blocked, start, goal):
    """Shortest 8-connected path of cells from start to goal avoiding blocked (H,W) bool, diagonal
    moves not cutting a blocked corner; octile-distance heuristic (admissible, consistent).
    Returns [(r, c), ...] from start to goal, or None when there is none. The start cell may be
    blocked (a robot brushing an inflated wall can still leave it)."""
    blocked = np.asarray(blocked, bool)
    h, w = blocked.shape
    start, goal = tuple(int(v) for v in start), tuple(int(v) for v in goal)
    for name, c in (("start", start), ("goal", goal)):
        if not (0 <= c[0] < h and 0 <= c[1] < w):
            raise InputError(f"astar: {name} {c} outside the {h}x{w} plan")
    if blocked[goal]:
        return None
    sq2 = math.sqrt(2) - 2.0

    def heur(r, c):
        dr, dc = abs(r - goal[0]), abs(c - goal[1])
        return dr + dc + sq2 * min(dr, dc)

    g = np.full((h, w), np.inf)
    parent = np.full((h, w), -1, np.int64)
    closed = np.zeros((h, w), bool)
    g[start] = 0.0
    heap = [(heur(*start), 0.0, start)]
    while heap:
        _, gc, (r, c) = heapq.heappop(heap)
        if closed[r, c]:
            continue
        closed[r, c] = True
        if (r, c) == goal:
            path = [goal]
            i = parent[goal]
            while i >= 0:
                path.append((int(i // w), int(i % w)))
                i = parent[path[-1]]
            return path[::-1]
        for dr, dc, cost in _MOVES:
            nr, nc = r + dr, c + dc
            if not (0 <= nr < h and 0 <= nc < w) or blocked[nr, nc] or closed[nr, nc]:
                continue
            if dr and dc and (blocked[r + dr, c] or blocked[r, c + dc]):
                continue
            ng = gc + cost
            if ng < g[nr, nc]:
                g[nr, nc] = ng
                parent[nr, nc] = r * w + c
                heapq.heappush(heap, (ng + heur(nr, nc), ng, (nr, nc)))
    return None


def path_blocked(path, blocked) -> bool:
    """Whether any cell of the path (after its first) is blocked."""
    blocked = np.asarray(blocked, bool)
    return any(blocked[r, c] for r, c in path[1:])


def path_length(cells) -> float:
    """Length in cells of a cell path."""
    p = np.asarray(cells, np.float64)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
