"""Distance to the path: the tracking figure that does not care about the schedule.

With time scaling the reference runs late on purpose, so the time-indexed error says
how far the schedule stretched, not how well the path is followed. These functions
measure the distance from each position to the nominal path (its polyline sampled
every `PATH_STEP_S` of nominal time; each distance is to the nearest segment).
"""

from __future__ import annotations

import numpy as np

from ssmp_ctrl.core.trajectory import Trajectory

PATH_STEP_S = 0.01  # nominal-time spacing of the path's polyline (5 mm at 0.5 m/s)
MAX_POINTS = 4000  # positions measured at most (evenly spaced through the run)
CHUNK = 256


def path_polyline(trajectory: Trajectory, s_end: float) -> np.ndarray:
    """The path's points over nominal time [0, s_end], shape (n, 2)."""
    n = max(2, int(np.ceil(s_end / PATH_STEP_S)) + 1)
    pts = [trajectory.at(s) for s in np.linspace(0.0, max(s_end, PATH_STEP_S), n)]
    return np.array([(d.x, d.y) for d in pts], dtype=float)


def distance_to_polyline(x: np.ndarray, y: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance (m) from each (x, y) to the nearest segment of `path`.

    Exact, without measuring every segment: with d_v the distance to the nearest vertex
    (a k-d tree) and L the longest segment, the nearest segment has an end within
    d_v + L/2 of the point (its closest point is at most d_v away and at most L/2 from
    one of its ends), so only the segments at the vertices in that ball are measured,
    with the same arithmetic as `distance_to_polyline_all` (bit for bit the same)."""
    from scipy.spatial import cKDTree  # only here: offline summaries

    p = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
    if len(path) < 2 or len(p) == 0:
        return distance_to_polyline_all(x, y, path)
    a, b = path[:-1], path[1:]
    ab = b - a
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    half = 0.5 * float(np.sqrt(ab2.max())) * (1 + 1e-9) + 1e-12
    tree = cKDTree(path)
    d_v, _ = tree.query(p)
    balls = tree.query_ball_point(p, d_v + half)
    counts = np.fromiter((len(v) for v in balls), int, len(balls))
    point = np.repeat(np.arange(len(p)), 2 * counts)
    vertex = np.concatenate([np.asarray(v, int) for v in balls])
    seg = np.stack([vertex - 1, vertex], axis=1).ravel()  # both segments at each vertex
    keep = (seg >= 0) & (seg < len(a))
    point, seg = point[keep], seg[keep]
    q = p[point]
    u = np.clip(np.einsum("ij,ij->i", q - a[seg], ab[seg]) / ab2[seg], 0.0, 1.0)
    nearest = a[seg] + u[:, None] * ab[seg]
    d = np.sqrt(((q - nearest) ** 2).sum(-1))
    out = np.full(len(p), np.inf)
    np.minimum.at(out, point, d)
    return out


def distance_to_polyline_all(x: np.ndarray, y: np.ndarray, path: np.ndarray) -> np.ndarray:
    """`distance_to_polyline` by measuring every segment (the reference; O(points·segments))."""
    a, b = path[:-1], path[1:]
    ab = b - a
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    p = np.stack([np.asarray(x, float), np.asarray(y, float)], axis=1)
    out = np.empty(len(p))
    for i in range(0, len(p), CHUNK):
        q = p[i : i + CHUNK, None, :]  # (c, 1, 2)
        u = np.clip(np.einsum("cij,ij->ci", q - a, ab) / ab2, 0.0, 1.0)
        nearest = a + u[..., None] * ab  # (c, n, 2)
        out[i : i + CHUNK] = np.sqrt(((q - nearest) ** 2).sum(-1)).min(axis=1)
    return out


def path_errors(
    trajectory: Trajectory, t: np.ndarray, x: np.ndarray, y: np.ndarray, s_end: float
) -> dict:
    """`final_path_error_m` (mean over the last 10 % of the run, as 'final' elsewhere) and
    `max_path_error_m`, to the path up to the reference's last position `s_end`."""
    if len(t) == 0:
        return {"final_path_error_m": None, "max_path_error_m": None}
    idx = np.unique(np.linspace(0, len(t) - 1, min(len(t), MAX_POINTS)).astype(int))
    d = distance_to_polyline(x[idx], y[idx], path_polyline(trajectory, s_end))
    tail = t[idx] >= t[len(t) - max(1, len(t) // 10)]
    return {"final_path_error_m": float(d[tail].mean()), "max_path_error_m": float(d.max())}
