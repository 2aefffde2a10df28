"""A small labelled street scene in numpy (classes of the built-in "demo" schema)."""

import numpy as np

ROAD, FACADE, POLE = 0, 4, 5
SENSOR = np.array([0.0, 0.0, 1.5])


def street_scene(step: float = 0.1):
    """Points (N, 3) float64 in the world frame, labels (N,) int, seen from SENSOR.

    A road patch (z = 0.05, x 2..7.8, y -4..4), a facade (x = 8.1, y -3..3, z 0.35..3) and a
    pole (radius 0.07 at (5.1, 2.1), z 0.35..3). At 0.2 m resolution every point lies at least
    0.03 m inside its voxel (float32 rounding never moves it to a neighbour), and the facade and
    the pole start above the road's voxels, so every voxel holds one class.
    """
    gx, gy = np.meshgrid(np.arange(2.05, 7.8, step), np.arange(-3.95, 4.0, step))
    road = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 0.05)], axis=1)
    wy, wz = np.meshgrid(np.arange(-2.95, 3.0, step), np.arange(0.35, 3.0, step))
    facade = np.stack([np.full(wy.size, 8.1), wy.ravel(), wz.ravel()], axis=1)
    angle, pz = np.meshgrid(np.linspace(0, 2 * np.pi, 24, endpoint=False),
                            np.arange(0.35, 3.0, step))
    pole = np.stack([5.1 + 0.07 * np.cos(angle.ravel()), 2.1 + 0.07 * np.sin(angle.ravel()),
                     pz.ravel()], axis=1)
    points = np.concatenate([road, facade, pole])
    labels = np.concatenate([np.full(len(road), ROAD), np.full(len(facade), FACADE),
                             np.full(len(pole), POLE)])
    return points, labels
