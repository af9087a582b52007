"""The distance to the path (`core.path_metrics`): the fast search is the exhaustive one."""

from __future__ import annotations


def test_the_path_distance_is_the_all_segments_distance_bit_for_bit() -> None:
    """`distance_to_polyline` (k-d tree, only the segments near each point) against
    measuring every segment, on each trajectory's 60 s path, points near it and far."""
    import numpy as np

    from ssmp_ctrl.core.path_metrics import (
        distance_to_polyline,
        distance_to_polyline_all,
        path_polyline,
    )
    from ssmp_ctrl.core.trajectory import make_trajectory

    rng = np.random.default_rng(7)
    for name in ("circle", "square", "figure8", "line"):
        path = path_polyline(make_trajectory(name), 60.0)
        near = path[rng.integers(0, len(path), 500)] + rng.normal(0, 0.05, (500, 2))
        far = rng.uniform(-5, 5, (500, 2))
        pts = np.concatenate([near, far, path[:50]])
        got = distance_to_polyline(pts[:, 0], pts[:, 1], path)
        assert np.array_equal(got, distance_to_polyline_all(pts[:, 0], pts[:, 1], path)), name
