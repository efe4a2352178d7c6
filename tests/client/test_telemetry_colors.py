"""Height colouring of the client's point cloud in Rerun (koopmanflow/telemetry/client.py)."""

import numpy as np

from koopmanflow.telemetry.client import height_colors


def test_lowest_point_blue_highest_yellow_and_a_flat_cloud_one_colour():
    pts = np.array([[0, 0, 0.0], [0.1, 0, 0.25], [0, 0.2, 0.5]], np.float32)
    c = height_colors(pts).astype(int)
    assert c.shape == (3, 3) and c.dtype == int
    assert c[0, 2] > c[0, 0] and c[2, 0] > c[2, 2] and c[2, 1] > c[2, 2]  # blue at the bottom, yellow on top
    assert np.array_equal(c[1], [30, 160, 150])  # the middle of the ramp
    flat = height_colors(np.zeros((5, 3), np.float32))
    assert (flat == flat[0]).all()
    assert height_colors(np.zeros((0, 3), np.float32)).shape == (0, 3)
