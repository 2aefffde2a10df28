"""The shared set-up of the client suites: one real semmapd per test module, a client and a
fresh map per test."""

import os
import unittest

import semmap
from scene import SENSOR, street_scene
from server_process import ServerProcess

RES = 0.2
_server = None


def server():
    return _server


def setUpModule():
    global _server
    _server = ServerProcess("--workers", "2").start()


def tearDownModule():
    try:
        code = _server.stop()
        if code != 0:
            raise AssertionError(f"semmapd exited with {code} on SIGTERM:\n{_server.log()}")
    finally:
        _server.cleanup()


def data_path(rel):
    """A file of the shared data folder, or None when absent: $SEMMAP_DATA_DIR, else
    ../shared/data beside the checkout ($SEMMAP_SOURCE_DIR), as for the C++ tests."""
    root = os.environ.get("SEMMAP_DATA_DIR") or os.path.join(
        os.environ.get("SEMMAP_SOURCE_DIR", ""), "..", "shared", "data")
    path = os.path.join(root, rel)
    return path if root and os.path.exists(path) else None


class ClientTestBase(unittest.TestCase):
    """A client of the module's server and a map named after the test (demo schema)."""

    def setUp(self):
        self.client = semmap.Client(_server.address, timeout_s=60)
        self.client.wait_ready()
        self.map = self.id().split(".")[-1].replace("test_", "m_")
        self.client.create_map(self.map, resolution_m=RES, label_schema="demo")

    def tearDown(self):
        try:
            self.client.delete_map(self.map)
        except semmap.NotFoundError:
            pass
        self.client.close()

    def ingest_street(self, scan_id="street/0001"):
        points, labels = street_scene()
        ack = self.client.ingest(self.map, points, origin=SENSOR, labels=labels, scan_id=scan_id,
                                 block_size=1000)
        status = self.client.wait_integrated(self.map, ack.seq)
        self.assertEqual(status.state, semmap.pb.ScanStatus.STATE_INTEGRATED,
                         status.failure_reason)
        return points, labels, ack


