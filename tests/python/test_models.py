"""Classifier models through the Python client, against a real semmapd: a model trained with
`semmap train` is uploaded and listed, ClassifyScan answers what `semmap classify` answers
offline, a map naming the model classifies unlabelled scans before fusion, and a model in use
cannot be deleted."""

import json
import os
import subprocess
import tempfile
import unittest

import grpc
import numpy as np

import semmap
from scene import SENSOR, street_scene

import harness

setUpModule, tearDownModule = harness.setUpModule, harness.tearDownModule


def semmap_cli() -> str:
    path = os.environ.get("SEMMAP_CLI", "")
    if not path or not os.access(path, os.X_OK):
        raise unittest.SkipTest("SEMMAP_CLI (the semmap binary) is not set")
    return path


def write_xyz(path, points, labels=None):
    with open(path, "w", encoding="ascii") as f:
        for i, p in enumerate(points):
            if labels is None:
                f.write(f"{p[0]:.17g} {p[1]:.17g} {p[2]:.17g}\n")
            else:
                f.write(f"{p[0]:.17g} {p[1]:.17g} {p[2]:.17g} {int(labels[i])}\n")


def read_ascii_ply_labels(path):
    """The label column of `semmap classify`'s ASCII PLY (x y z label confidence)."""
    with open(path, encoding="ascii") as f:
        lines = f.read().splitlines()
    body = lines[lines.index("end_header") + 1:]
    return np.array([int(line.split()[3]) for line in body], dtype=np.int32)


class ModelsTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.points, cls.labels = street_scene()
        cls.train_xyz = os.path.join(cls.tmp.name, "street.xyz")
        write_xyz(cls.train_xyz, cls.points, cls.labels)
        cls.model_path = os.path.join(cls.tmp.name, "street.smodel")
        out = subprocess.run(
            [semmap_cli(), "train", "--backend", "unary.rf", "--trees", "4", "--labels", "demo",
             "--out", cls.model_path, "--json", cls.train_xyz],
            capture_output=True, text=True, timeout=300)
        if out.returncode != 0:
            raise AssertionError(f"semmap train failed: {out.stderr}")
        # The scene to classify: the same street shifted by 0.37 m (other points).
        cls.other = cls.points + np.array([0.37, 0.0, 0.0])

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def setUp(self):
        self.client = semmap.Client(harness.server().address, timeout_s=120)
        self.client.wait_ready()

    def tearDown(self):
        for m in ("py-model-map",):
            try:
                self.client.delete_map(m)
            except semmap.NotFoundError:
                pass
        for name in [m.name for m in self.client.list_models()]:
            self.client.delete_model(name)
        self.client.close()

    def test_upload_list_classify_and_map(self):
        info = self.client.upload_model("py-rf", self.model_path)
        self.assertEqual(info.name, "py-rf")
        self.assertEqual(info.backend, "unary.rf")
        self.assertEqual(info.schema.name, "demo")
        self.assertEqual(len(info.schema.classes), 9)
        self.assertEqual(info.size_bytes, os.path.getsize(self.model_path))
        listed = {m.name: m for m in self.client.list_models()}
        self.assertIn("py-rf", listed)
        self.assertEqual(listed["py-rf"].backend, "unary.rf")
        with self.assertRaises(semmap.AlreadyExistsError):
            with open(self.model_path, "rb") as f:
                self.client.upload_model("py-rf", f.read())

        # ClassifyScan equals `semmap classify` with the same model file offline.
        r = self.client.classify_scan("py-rf", self.other, probabilities=True, block_size=1000)
        self.assertEqual(r.labels.shape, (len(self.other),))
        self.assertEqual(r.probabilities.shape, (len(self.other), 9))
        np.testing.assert_allclose(r.probabilities.sum(axis=1), 1.0, atol=1e-4)
        np.testing.assert_array_equal(
            r.confidence, r.probabilities[np.arange(len(self.other)), r.labels])
        other_xyz = os.path.join(self.tmp.name, "other.xyz")
        write_xyz(other_xyz, self.other)
        out_ply = os.path.join(self.tmp.name, "other.ply")
        out = subprocess.run([semmap_cli(), "classify", "--model", self.model_path, "--out",
                              out_ply, other_xyz], capture_output=True, text=True, timeout=300)
        self.assertEqual(out.returncode, 0, out.stderr)
        np.testing.assert_array_equal(r.labels, read_ascii_ply_labels(out_ply))
        # The model learnt the street: most points get their class.
        self.assertGreater(np.mean(r.labels == self.labels), 0.8)

        # A NaN point comes back as -1 at its place.
        bad = self.other.copy()
        bad[5] = np.nan
        r2 = self.client.classify_scan("py-rf", bad)
        self.assertEqual(r2.labels[5], -1)
        self.assertEqual(r2.confidence[5], 0.0)

        # A map naming the model classifies the scans sent without labels.
        m = self.client.create_map("py-model-map", 0.2, "demo", model="py-rf")
        self.assertEqual(m.config.model, "py-rf")
        self.assertEqual(m.model.backend, "unary.rf")
        ack = self.client.ingest("py-model-map", self.other, origin=SENSOR, scan_id="u/1")
        self.assertEqual(ack.classified_by, "py-rf")
        status = self.client.wait_integrated("py-model-map", ack.seq)
        self.assertEqual(status.state, semmap.pb.ScanStatus.STATE_INTEGRATED,
                         status.failure_reason)
        self.assertEqual(status.classified_by, "py-rf")
        q = self.client.query_points("py-model-map", self.other)
        occupied = q.state == semmap.OCCUPIED
        self.assertGreater(occupied.mean(), 0.9)
        self.assertTrue(np.all(q.argmax[occupied] >= 0))
        # The voxels' fused classes mostly agree with the per-point classes.
        self.assertGreater(np.mean(q.argmax[occupied] == r.labels[occupied]), 0.8)

        # A model in use cannot be deleted.
        with self.assertRaises(semmap.SemmapError) as e:
            self.client.delete_model("py-rf")
        self.assertEqual(e.exception.code, grpc.StatusCode.FAILED_PRECONDITION)
        self.assertIn("py-model-map", str(e.exception))
        self.client.delete_map("py-model-map")
        self.client.delete_model("py-rf")
        self.assertEqual([m.name for m in self.client.list_models()], [])

    def test_bad_models_and_names(self):
        with open(self.model_path, "rb") as f:
            good = f.read()
        corrupt = bytearray(good)
        corrupt[len(corrupt) // 2] ^= 0x40
        with self.assertRaises(semmap.InvalidArgumentError):
            self.client.upload_model("broken", bytes(corrupt))
        with self.assertRaises(semmap.NotFoundError):
            self.client.classify_scan("no-such-model", self.other)
        with self.assertRaises(semmap.NotFoundError):
            self.client.create_map("py-model-map", 0.2, "demo", model="no-such-model")
        self.client.upload_model("py-rf", good)
        with self.assertRaises(semmap.SemmapError) as e:
            self.client.create_map("py-model-map", 0.2, "oakland5", model="py-rf")
        self.assertEqual(e.exception.code, grpc.StatusCode.FAILED_PRECONDITION)
        self.assertEqual([m.name for m in self.client.list_models()], ["py-rf"])


if __name__ == "__main__":
    unittest.main()
