#!/usr/bin/python3
"""Builds a semantic map on a running semmapd from KITTI Velodyne frames with SemanticKITTI labels.

    PYTHONPATH=clients/python:build/clients/python/gen /usr/bin/python3 \
        clients/python/examples/kitti_map.py --server 127.0.0.1:50051 \
        --scans ../shared/data/semantickitti-seq00-near-gt \
        --poses ../shared/data/kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt \
        --calib ../shared/data/kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt \
        --frames 20 30 --out out/kitti

Each frame NNNNNN.bin (float32 x, y, z, reflectance) with NNNNNN.label (uint32; the low 16 bits
are the label code: SemanticKITTI's original ids in its own files, --labels semantickitti; the
train ids 0..18 in the shared near-ground-truth frames, --labels semantickitti-train, the
default) is sent with its pose in a z-up world, the Velodyne frame of frame 0:
T_world_velo(i) = Tr^-1 * P_i * Tr (P_i: the camera-0 pose of frame i, Tr: Velodyne to camera 0),
as its 4x4 matrix (the server applies it exactly). Prints the map's size and the classes of its
occupied voxels, and exports a .ot and a .ply.
"""

import argparse
import os
import sys

import numpy as np

import semmap


def read_poses(path):
    rows = np.loadtxt(path, dtype=np.float64).reshape(-1, 12)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :4] = rows.reshape(-1, 3, 4)
    return poses


def read_velo_to_cam(path):
    with open(path) as f:
        for line in f:
            if line.startswith("Tr:"):
                T = np.eye(4)
                T[:3, :4] = np.array(line.split()[1:], dtype=np.float64).reshape(3, 4)
                return T
    raise ValueError(f"{path}: no 'Tr:' line")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", required=True, help="HOST:PORT of semmapd")
    ap.add_argument("--scans", required=True, help="folder of NNNNNN.bin / NNNNNN.label")
    ap.add_argument("--poses", required=True, help="KITTI poses file (camera 0, 12 numbers a line)")
    ap.add_argument("--calib", required=True, help="KITTI calib.txt with the Tr line")
    ap.add_argument("--frames", type=int, nargs="+", required=True)
    ap.add_argument("--map", default="kitti")
    ap.add_argument("--resolution", type=float, default=0.2)
    ap.add_argument("--max-range", type=float, default=30.0)
    ap.add_argument("--labels", default="semantickitti-train",
                    help="the map's label schema: semantickitti (original ids) or "
                         "semantickitti-train (train ids 0..18)")
    ap.add_argument("--out", help="folder for the exports (none: no export)")
    args = ap.parse_args(argv)

    poses = read_poses(args.poses)
    Tr = read_velo_to_cam(args.calib)
    Tr_inv = np.linalg.inv(Tr)
    with semmap.Client(args.server) as c:
        c.wait_ready()
        try:
            c.create_map(args.map, args.resolution, args.labels, max_range_m=args.max_range)
        except semmap.AlreadyExistsError:
            print(f"map '{args.map}' exists: adding to it (frames already sent are skipped)")
        last = None
        for i in args.frames:
            stem = os.path.join(args.scans, f"{i:06d}")
            scan = np.fromfile(stem + ".bin", dtype=np.float32).reshape(-1, 4)
            codes = (np.fromfile(stem + ".label", dtype=np.uint32) & 0xFFFF).astype(np.int32)
            T_world_velo = Tr_inv @ poses[i] @ Tr
            # Orthonormalise: the poses file rounds to 7 digits.
            u, _, vt = np.linalg.svd(T_world_velo[:3, :3])
            T_world_velo[:3, :3] = u @ vt
            # Raw codes: the map's schema maps them to its classes (and counts those it does not).
            last = c.ingest(args.map, scan[:, :3], T_world_sensor=T_world_velo, raw_codes=codes,
                            intensity=scan[:, 3], scan_id=f"seq00/{i:06d}")
            unmapped = (f", {last.points_unmapped_label} with label codes the schema does not map"
                        if last.points_unmapped_label else "")
            print(f"frame {i}: {last.points_received} points, seq {last.seq}"
                  f"{' (already sent)' if last.duplicate else ''}{unmapped}")
        status = c.wait_integrated(args.map, last.seq, timeout_s=300)
        if status.state != semmap.pb.ScanStatus.STATE_INTEGRATED:
            print(f"scan {last.seq} failed: {status.failure_reason}", file=sys.stderr)
            return 1
        info = c.get_map(args.map)
        print(f"map '{info.name}': {info.scans_integrated} scans, {info.tiles} tiles, "
              f"{info.nodes} nodes, {info.memory_bytes / 2**20:.1f} MiB")

        r = args.max_range
        occupied = c.query_region_all(args.map, (-r, -r, -5), (r, r, 5), exclude_free=True,
                                      page_size=100000)
        names = [k.name for k in info.schema.classes]
        ids, counts = np.unique(occupied.argmax, return_counts=True)
        print(f"{len(occupied)} occupied voxels within {r} m:")
        for k, n in sorted(zip(ids, counts), key=lambda t: -t[1]):
            print(f"  {names[k] if k >= 0 else 'unlabelled':>14}  {n}")
        if args.out:
            os.makedirs(args.out, exist_ok=True)
            for fmt, ext in (("color_ot", ".ot"), ("ply", ".ply")):
                files = c.export(args.map, fmt, os.path.join(args.out, args.map + ext))
                print("wrote", ", ".join(files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
