"""Server lifecycle through the Python client: back-pressure retries, SIGTERM, restart."""

import concurrent.futures
import unittest

import grpc
import numpy as np

import semmap
from scene import SENSOR, street_scene
from server_process import ServerProcess


def big_scan(seed: int, n: int = 60000):
    """Random rays of 2 to 8 m (a few hundred ms to integrate, so a 1-scan queue fills up)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return SENSOR + d * rng.uniform(2, 8, size=(n, 1))


class BackpressureTest(unittest.TestCase):
    def setUp(self):
        self.server = ServerProcess("--workers", "1", "--queue-capacity", "1").start()
        self.client = semmap.Client(self.server.address)
        self.client.wait_ready()
        self.client.create_map("busy", 0.2, "demo")

    def tearDown(self):
        self.client.close()
        try:
            self.assertEqual(self.server.stop(), 0, self.server.log())
        finally:
            self.server.cleanup()

    def ingest_many(self, max_retries: int):
        def one(i):
            try:
                return self.client.ingest("busy", big_scan(i), origin=SENSOR,
                                          scan_id=f"busy/{max_retries}/{i}",
                                          max_retries=max_retries)
            except semmap.ResourceExhaustedError as e:
                return e

        with concurrent.futures.ThreadPoolExecutor(6) as pool:
            return list(pool.map(one, range(12)))

    def test_full_queue_is_retried_after_the_servers_hint(self):
        # Without retries some scans are refused, each with the server's retry-after-ms.
        refused = [r for r in self.ingest_many(max_retries=0)
                   if isinstance(r, semmap.SemmapError)]
        self.assertGreater(len(refused), 0, "the 1-scan queue never filled")
        for e in refused:
            self.assertEqual(e.code, grpc.StatusCode.RESOURCE_EXHAUSTED)
            self.assertEqual(e.retry_after_ms, 500)
        self.client.wait_integrated("busy", timeout_s=240)
        # With retries every scan is acknowledged, some after waiting (generous budgets: the
        # sanitizer build integrates several times slower).
        results = self.ingest_many(max_retries=500)
        self.assertTrue(all(isinstance(r, semmap.IngestResult) for r in results), results)
        self.assertGreater(max(r.attempts for r in results), 1)
        self.assertEqual(len({r.seq for r in results}), len(results))
        last = self.client.wait_integrated("busy", max(r.seq for r in results), timeout_s=240)
        self.assertEqual(last.state, semmap.pb.ScanStatus.STATE_INTEGRATED)


class RestartTest(unittest.TestCase):
    def test_sigterm_then_restart_keeps_maps_and_scan_ids(self):
        server = ServerProcess().start()
        try:
            points, labels = street_scene()
            with semmap.Client(server.address) as c:
                c.wait_ready()
                c.create_map("kept", 0.2, "demo")
                ack = c.ingest("kept", points, origin=SENSOR, labels=labels, scan_id="k/1")
                c.wait_integrated("kept", ack.seq)
                before = c.query_points("kept", points)
            self.assertEqual(server.stop(), 0, server.log())
            self.assertIn("received signal 15", server.log())

            again = ServerProcess(data_dir=server.data_dir).start()
            try:
                with semmap.Client(again.address) as c:
                    c.wait_ready()
                    info = c.get_map("kept")
                    self.assertEqual(info.scans_acknowledged, ack.seq)
                    dup = c.ingest("kept", points, origin=SENSOR, labels=labels, scan_id="k/1")
                    self.assertEqual(dup.seq, ack.seq)
                    self.assertTrue(dup.duplicate)
                    c.wait_integrated("kept", ack.seq)
                    after = c.query_points("kept", points)
                    np.testing.assert_array_equal(after.state, before.state)
                    np.testing.assert_array_equal(after.argmax, before.argmax)
                    np.testing.assert_allclose(after.occupancy, before.occupancy, rtol=1e-6)
                self.assertEqual(again.stop(), 0, again.log())
            finally:
                again.cleanup()
        finally:
            server.cleanup()


if __name__ == "__main__":
    unittest.main()
