"""The Python client on real KITTI frames (skipped when the shared data folder is absent)."""

import contextlib
import importlib.util
import io
import os
import struct
import subprocess
import tempfile
import unittest

import numpy as np

import semmap
import harness
from harness import ClientTestBase, data_path, server

# One server for the module (unittest calls these by name).
setUpModule, tearDownModule = harness.setUpModule, harness.tearDownModule


class KittiTest(ClientTestBase):
    def test_kitti_frame_from_the_shared_data(self):
        bin_path = data_path("semantickitti-seq00-near-gt/000020.bin")
        label_path = data_path("semantickitti-seq00-near-gt/000020.label")
        if not bin_path or not label_path:
            self.skipTest("shared data absent: semantickitti-seq00-near-gt/000020.{bin,label}")
        scan = np.fromfile(bin_path, dtype=np.float32).reshape(-1, 4)
        # These labels are SemanticKITTI's 19 train ids minus 1: the "semantickitti-train" class ids.
        labels = (np.fromfile(label_path, dtype=np.uint32) & 0xFFFF).astype(np.int64)
        self.assertEqual(len(scan), len(labels))
        self.client.create_map("kitti", 0.2, "semantickitti-train")
        try:
            ack = self.client.ingest("kitti", scan[:, :3], T_world_sensor=np.eye(4),
                                     labels=labels, intensity=scan[:, 3], scan_id="00/000020")
            self.assertEqual(ack.points_received, len(scan))
            status = self.client.wait_integrated("kitti", ack.seq)
            self.assertEqual(status.state, semmap.pb.ScanStatus.STATE_INTEGRATED,
                             status.failure_reason)
            self.assertEqual(status.points_used, len(scan))
            near = np.linalg.norm(scan[:, :3], axis=1) < 20
            r = self.client.query_points("kitti", scan[near, :3])
            self.assertGreater(np.mean(r.state == semmap.OCCUPIED), 0.99)
            # Voxels on class borders hold the majority class; most points keep theirs.
            agree = np.mean(r.argmax == labels[near])
            self.assertGreater(agree, 0.9)
        finally:
            self.client.delete_map("kitti")

    def test_the_python_clients_map_is_the_offline_map_node_for_node(self):
        """Issue 14: a frame sent with its 4x4 pose is the map `semmap map build` makes from the
        same file and matrix, byte for byte in every tile; the pose as a quaternion is not."""
        bin_path = data_path("semantickitti-seq00-near-gt/000020.bin")
        label_path = data_path("semantickitti-seq00-near-gt/000020.label")
        poses = data_path("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt")
        calib = data_path("kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt")
        if not (bin_path and label_path and poses and calib):
            self.skipTest("shared data absent: semantickitti-seq00-near-gt/000020.{bin,label}, "
                          "kitti-seq00-poses-calib")
        example = load_example("kitti_map")
        Tr = example.read_velo_to_cam(calib)
        T = np.linalg.inv(Tr) @ example.read_poses(poses)[20] @ Tr  # the velodyne's z-up pose
        scan = np.fromfile(bin_path, dtype=np.float32).reshape(-1, 4)
        codes = (np.fromfile(label_path, dtype=np.uint32) & 0xFFFF).astype(np.int32)
        with tempfile.TemporaryDirectory() as d:
            # The same matrix for the CLI: a poses file whose line 20 is T (repr keeps every bit)
            # with an identity calibration, so that the CLI's Tr^-1 * P * Tr is T exactly.
            with open(os.path.join(d, "poses.txt"), "w") as f:
                for i in range(21):
                    M = T if i == 20 else np.eye(4)
                    f.write(" ".join(repr(float(v)) for v in M[:3, :4].reshape(-1)) + "\n")
            with open(os.path.join(d, "calib.txt"), "w") as f:
                f.write("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
            offline = os.path.join(d, "offline.smap")
            cli = subprocess.run(
                [os.environ["SEMMAP_CLI"], "map", "build", "--out", offline, "--resolution",
                 "0.1", "--labels", "semantickitti-train", "--max-range", "30", "--poses",
                 os.path.join(d, "poses.txt"), "--calib", os.path.join(d, "calib.txt"),
                 bin_path], capture_output=True, text=True)
            self.assertEqual(cli.returncode, 0, cli.stderr)
            tiles = {}
            for name, pose in (("exact", T),
                               ("quaternion", (T[:3, 3], semmap.quaternion_from_rotation(T[:3, :3])))):
                self.client.create_map(name, 0.1, "semantickitti-train", max_range_m=30.0)
                try:
                    ack = self.client.ingest(name, scan[:, :3], T_world_sensor=pose,
                                             raw_codes=codes, scan_id="00/000020")
                    self.assertEqual(ack.points_unmapped_label, 0)
                    status = self.client.wait_integrated(name, ack.seq)
                    self.assertEqual(status.state, semmap.pb.ScanStatus.STATE_INTEGRATED,
                                     status.failure_reason)
                    files = self.client.export(name, "smap", os.path.join(d, name + ".smap"))
                    tiles[name] = smap_tiles(files[0])
                finally:
                    self.client.delete_map(name)
            self.assertEqual(tiles["exact"], smap_tiles(offline))
            self.assertNotEqual(tiles["quaternion"], tiles["exact"],
                                "a normalized quaternion moves some points into other voxels")

    def test_original_and_train_ids_give_the_same_map_with_their_schemas(self):
        """A SemanticKITTI .label with its original ids (made here from the shared frame's train
        ids) sent to a "semantickitti" map gives the map of the train ids in a
        "semantickitti-train" map; train ids sent to the original-id map are refused, naming the
        train-id schema."""
        bin_path = data_path("semantickitti-seq00-near-gt/000020.bin")
        label_path = data_path("semantickitti-seq00-near-gt/000020.label")
        if not bin_path or not label_path:
            self.skipTest("shared data absent: semantickitti-seq00-near-gt/000020.{bin,label}")
        scan = np.fromfile(bin_path, dtype=np.float32).reshape(-1, 4)
        train = (np.fromfile(label_path, dtype=np.uint32) & 0xFFFF).astype(np.int64)
        # semantic-kitti.yaml's learning_map_inv (train id t is its t + 1), moving cars (252)
        # for every other car point, and an instance id in the upper 16 bits of car points.
        inverse = np.array([10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72,
                            80, 81], dtype=np.uint32)
        original = inverse[train]
        car = original == 10
        original[car & (np.arange(len(original)) % 2 == 1)] = 252
        original[car] |= np.uint32(3 << 16)
        codes = (original & 0xFFFF).astype(np.int32)
        with tempfile.TemporaryDirectory() as d:
            tiles = {}
            for name, schema, c in (("original", "semantickitti", codes),
                                    ("train", "semantickitti-train", train)):
                self.client.create_map(name, 0.2, schema, max_range_m=30.0)
                try:
                    ack = self.client.ingest(name, scan[:, :3], T_world_sensor=np.eye(4),
                                             raw_codes=c, scan_id="00/000020")
                    self.assertEqual(ack.points_unmapped_label, 0)
                    status = self.client.wait_integrated(name, ack.seq)
                    self.assertEqual(status.points_unmapped_label, 0)
                    if name == "original":
                        with self.assertRaises(semmap.InvalidArgumentError) as e:
                            self.client.ingest(name, scan[:, :3], T_world_sensor=np.eye(4),
                                               raw_codes=train, scan_id="train-ids")
                        self.assertIn("'semantickitti-train'", e.exception.details)
                    files = self.client.export(name, "smap", os.path.join(d, name + ".smap"))
                    tiles[name] = smap_tiles(files[0])
                finally:
                    self.client.delete_map(name)
            self.assertEqual(tiles["original"], tiles["train"])

    def test_kitti_example_places_frames_in_one_world(self):
        scans = data_path("semantickitti-seq00-near-gt")
        poses = data_path("kitti-seq00-poses-calib/KITTI_00_gt_poses_evo.txt")
        calib = data_path("kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt")
        if not (scans and poses and calib):
            self.skipTest("shared data absent: semantickitti-seq00-near-gt, "
                          "kitti-seq00-poses-calib")
        example = load_example("kitti_map")
        out = io.StringIO()
        with tempfile.TemporaryDirectory() as d, contextlib.redirect_stdout(out):
            rc = example.main(["--server", server().address, "--scans", scans, "--poses", poses,
                               "--calib", calib, "--frames", "20", "--map", "kitti-example",
                               "--out", d])
            exported = sorted(os.listdir(d))
        try:
            self.assertEqual(rc, 0, out.getvalue())
            self.assertIn("frame 20: 124553 points, seq 1", out.getvalue())
            self.assertEqual(exported, ["kitti-example.ot", "kitti-example.ot.origin.json",
                                        "kitti-example.ply"])
            # Frame 30 (9 m further on) placed with its pose lands on frame 20's surfaces far
            # more often than left in the sensor frame.
            Tr = example.read_velo_to_cam(calib)
            T30 = np.linalg.inv(Tr) @ example.read_poses(poses)[30] @ Tr
            scan = np.fromfile(os.path.join(scans, "000030.bin"), dtype=np.float32)
            xyz = scan.reshape(-1, 4)[:, :3].astype(np.float64)
            near = xyz[np.linalg.norm(xyz, axis=1) < 15]
            posed = self.client.query_points("kitti-example", near @ T30[:3, :3].T + T30[:3, 3])
            unposed = self.client.query_points("kitti-example", near)
            hit_posed = np.mean(posed.state == semmap.OCCUPIED)
            hit_unposed = np.mean(unposed.state == semmap.OCCUPIED)
            self.assertGreater(hit_posed, 0.3)
            self.assertGreater(hit_posed, 3 * hit_unposed)
        finally:
            self.client.delete_map("kitti-example")


def smap_tiles(path):
    """The tiles of a .smap file (docs/formats.md) as [(x, y, z, tile record bytes)]: equal for
    two files exactly when their maps are equal node for node, whoever wrote them and whatever
    their schemas' JSON (which moves the records' offsets)."""
    with open(path, "rb") as f:
        data = f.read()
    (header_len,) = struct.unpack_from("<I", data, 16)
    index = 24 + header_len
    (count,) = struct.unpack_from("<I", data, index)
    tiles = []
    for i in range(count):
        x, y, z, offset, length, _ = struct.unpack_from("<iiiQQI", data, index + 4 + 32 * i)
        tiles.append((x, y, z, data[offset:offset + length]))
    return tiles


def load_example(name):
    """clients/python/examples/<name>.py as a module."""
    path = os.path.join(os.path.dirname(semmap.__file__), "..", "examples", name + ".py")
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module



if __name__ == "__main__":
    unittest.main()
