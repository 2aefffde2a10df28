#!/usr/bin/python3
"""A generated map of several million voxels for the viewer's measurement (bench/run_viewer_bench).

    viewer_map.py ADDRESS MAP [SIDE_M]

Creates MAP (0.2 m, the demo schema) on the semmapd at ADDRESS and ingests, endpoints only (no
ray casting, so it takes seconds), a square town of SIDE_M metres (default 300): the ground as
road, walkway and grass bands, a grid of buildings (facade shells), poles and trees. Prints the
number of points ingested. Uses the Python client (clients/python) and numpy.
"""

import sys

import numpy as np

import semmap

ROAD, WALKWAY, GRASS, CURB, FACADE, POLE, WIRE, VEGETATION, VEHICLE = range(9)
RES = 0.2


def town(side_m, rng):
    n = int(side_m / RES)
    g = (np.arange(n) + 0.5) * RES - side_m / 2
    x, y = np.meshgrid(g, g, indexing="ij")
    x, y = x.ravel(), y.ravel()
    # Ground bands along x every 40 m: 12 m of road, 3 m of walkway each side, grass between.
    u = np.mod(y, 40.0)
    ground = np.full(x.shape, GRASS, np.int32)
    ground[u < 12] = ROAD
    ground[(u >= 12) & (u < 15)] = WALKWAY
    ground[(u >= 37)] = WALKWAY
    parts = [(np.stack([x, y, np.zeros_like(x)], 1), ground)]
    # Buildings: 16 x 16 m shells, 6..18 m high, in the grass between the roads.
    for bx in np.arange(-side_m / 2 + 10, side_m / 2 - 20, 30.0):
        for by in np.arange(-side_m / 2 + 16, side_m / 2 - 24, 40.0):
            h = rng.uniform(6, 18)
            s = np.arange(0, 16, RES)
            zz = np.arange(RES, h, RES)
            a, z = np.meshgrid(s, zz, indexing="ij")
            a, z = a.ravel(), z.ravel()
            for wall in (
                np.stack([bx + a, np.full_like(a, by), z], 1),
                np.stack([bx + a, np.full_like(a, by + 16), z], 1),
                np.stack([np.full_like(a, bx), by + a, z], 1),
                np.stack([np.full_like(a, bx + 16), by + a, z], 1),
            ):
                parts.append((wall, np.full(len(wall), FACADE, np.int32)))
    # Trees along the walkways: a trunk (pole) and a crown (vegetation) every 10 m.
    for tx in np.arange(-side_m / 2 + 5, side_m / 2, 10.0):
        for ty in np.arange(-side_m / 2 + 13.5, side_m / 2, 40.0):
            trunk = np.stack([np.full(15, tx), np.full(15, ty), np.arange(1, 16) * RES], 1)
            parts.append((trunk, np.full(15, POLE, np.int32)))
            c = rng.normal(size=(1500, 3)) * [1.5, 1.5, 1.2] + [tx, ty, 4.5]
            parts.append((c, np.full(len(c), VEGETATION, np.int32)))
    xyz = np.concatenate([p for p, _ in parts]).astype(np.float32)
    labels = np.concatenate([l for _, l in parts])
    return xyz, labels


def main():
    address, name = sys.argv[1], sys.argv[2]
    side = float(sys.argv[3]) if len(sys.argv) > 3 else 300.0
    xyz, labels = town(side, np.random.default_rng(7))
    with semmap.Client(address) as c:
        c.wait_ready()
        c.create_map(name, RES, "demo")
        chunk = 2_000_000
        for i in range(0, len(xyz), chunk):
            c.ingest(name, xyz[i:i + chunk], labels=labels[i:i + chunk], no_raycast=True,
                     scan_id=f"town-{i // chunk}")
        c.wait_integrated(name, timeout_s=600)
        info = c.get_map(name)
    print(f"{len(xyz)} points, {info.nodes} octree nodes")


if __name__ == "__main__":
    main()
