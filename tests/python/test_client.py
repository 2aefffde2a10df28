"""The Python client against a real semmapd on loopback (started once for this module)."""

import json
import os
import tempfile
import threading
import time
import unittest

import grpc
import numpy as np

import semmap
from scene import FACADE, POLE, ROAD, SENSOR, street_scene

import harness
from harness import RES, ClientTestBase

# One server for the module (unittest calls these by name).
setUpModule, tearDownModule = harness.setUpModule, harness.tearDownModule


class MapsTest(ClientTestBase):
    def test_enums_one_spelling_old_ones_warn(self):
        info = self.client.create_map("spelled", RES, "demo", fusion="max_confidence",
                                      layout="top_k", top_k=2)
        self.assertEqual(info.config.fusion, semmap.pb.FUSION_RULE_MAX_CONFIDENCE)
        self.assertEqual(info.config.layout, semmap.pb.PAYLOAD_LAYOUT_TOP_K)
        self.client.delete_map("spelled")
        with self.assertWarnsRegex(DeprecationWarning, "fusion='max' is deprecated, use "
                                   "'max_confidence'"):
            info = self.client.create_map("old-spelling", RES, "demo", fusion="max")
        self.assertEqual(info.config.fusion, semmap.pb.FUSION_RULE_MAX_CONFIDENCE)
        with self.assertWarnsRegex(DeprecationWarning, "layout='topk' is deprecated"):
            self.client.delete_map("old-spelling")
            info = self.client.create_map("old-spelling", RES, "demo", layout="topk")
        self.assertEqual(info.config.layout, semmap.pb.PAYLOAD_LAYOUT_TOP_K)
        self.client.delete_map("old-spelling")
        with self.assertRaisesRegex(ValueError, "fusion must be one of"):
            self.client.create_map("nope", RES, "demo", fusion="nope")

    def test_create_get_list_delete(self):
        info = self.client.create_map("second.map-2", 0.05, "semantickitti", fusion="counting",
                                      max_range_m=40)
        self.assertEqual(info.name, "second.map-2")
        self.assertAlmostEqual(info.config.resolution_m, 0.05)
        self.assertEqual(info.config.fusion, semmap.pb.FUSION_RULE_COUNTING)
        self.assertAlmostEqual(info.config.max_range_m, 40)
        self.assertEqual(info.schema.name, "semantickitti")
        self.assertEqual(info.scans_acknowledged, 0)

        got = self.client.get_map(self.map)
        self.assertAlmostEqual(got.config.resolution_m, RES)
        self.assertEqual([c.name for c in got.schema.classes][:2], ["road", "walkway"])
        names = {m.name for m in self.client.list_maps()}
        self.assertTrue({self.map, "second.map-2"} <= names, names)

        self.client.delete_map("second.map-2")
        with self.assertRaises(semmap.NotFoundError) as e:
            self.client.get_map("second.map-2")
        self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
        self.assertNotIn("second.map-2", {m.name for m in self.client.list_maps()})
        with self.assertRaises(semmap.NotFoundError):
            self.client.delete_map("second.map-2")

    def test_custom_schema_as_dict(self):
        schema = {"name": "two", "classes": [{"id": 0, "name": "ground", "color": [0, 255, 0]},
                                             {"id": 1, "name": "thing", "color": [255, 0, 0]}]}
        info = self.client.create_map("two-classes", 0.1, schema)
        try:
            self.assertEqual([c.name for c in info.schema.classes], ["ground", "thing"])
            self.assertEqual(info.schema.classes[0].rgb, 0x00FF00)
        finally:
            self.client.delete_map("two-classes")

    def test_errors_carry_code_and_message(self):
        with self.assertRaises(semmap.AlreadyExistsError) as e:
            self.client.create_map(self.map, RES, "demo")
        self.assertEqual(e.exception.code, grpc.StatusCode.ALREADY_EXISTS)
        self.assertIn(self.map, str(e.exception))
        self.assertEqual(e.exception.method, "CreateMap")

        with self.assertRaises(semmap.InvalidArgumentError) as e:
            self.client.create_map("bad-res", float("nan"), "demo")
        self.assertIn("resolution_m", e.exception.details)
        with self.assertRaises(semmap.InvalidArgumentError) as e:
            self.client.create_map("bad name!", 0.1, "demo")
        with self.assertRaises(semmap.NotFoundError) as e:
            self.client.create_map("bad-schema", 0.1, "no-such-schema")
        self.assertIn("label_schema", e.exception.details)

        pts = np.zeros((4, 3)) + [1.0, 0, 0]
        for call in (lambda: self.client.get_map("nope"),
                     lambda: self.client.ingest("nope", pts, origin=(0, 0, 0)),
                     lambda: self.client.query_points("nope", pts),
                     lambda: list(self.client.query_region("nope", (0, 0, 0), (1, 1, 1))),
                     lambda: self.client.export("nope", "bt", tempfile.gettempdir()),
                     lambda: self.client.scan_status("nope", seq=1)):
            with self.assertRaises(semmap.NotFoundError) as e:
                call()
            self.assertEqual(e.exception.code, grpc.StatusCode.NOT_FOUND)
            self.assertIn("nope", e.exception.details)

        with self.assertRaises(semmap.InvalidArgumentError) as e:
            self.client.ingest(self.map, pts, T_world_sensor=((0, 0, 0), (0, 0, 0, float("nan"))))
        self.assertEqual(e.exception.code, grpc.StatusCode.INVALID_ARGUMENT)
        self.assertIn("quaternion", e.exception.details)
        with self.assertRaises(semmap.InvalidArgumentError) as e:
            self.client.ingest(self.map, pts, T_world_sensor=((0, 0, 0), (0, 0, 0, 2.0)))
        self.assertIn("norm", e.exception.details)
        with self.assertRaises(semmap.InvalidArgumentError) as e:
            self.client.ingest(self.map, pts, origin=(0, 0, 0), labels=np.array([0, 1, 2, 99]))
        self.assertIn("class_ids", e.exception.details)
        with self.assertRaises(semmap.OutOfRangeError):
            self.client.ingest(self.map, pts * 1e9, origin=(0, 0, 0))
        with self.assertRaises(semmap.InvalidArgumentError) as e:
            list(self.client.query_region(self.map, (1, 1, 1), (0, 2, 2)))
        self.assertIn("box", e.exception.details)
        # Nothing of the rejected scans was journaled.
        self.assertEqual(self.client.get_map(self.map).scans_acknowledged, 0)

    def test_no_server(self):
        with semmap.Client("127.0.0.1:1", timeout_s=2) as c:
            with self.assertRaises(semmap.UnavailableError):
                c.wait_ready(timeout_s=0.5)
            with self.assertRaises(semmap.SemmapError) as e:
                c.list_maps()
            self.assertIn(e.exception.code, (grpc.StatusCode.UNAVAILABLE,
                                             grpc.StatusCode.DEADLINE_EXCEEDED))

    def test_client_side_checks_name_the_argument(self):
        with self.assertRaisesRegex(ValueError, r"points must have shape \(N, 3\)"):
            self.client.ingest(self.map, np.zeros((5, 2)), origin=(0, 0, 0))
        with self.assertRaisesRegex(ValueError, "labels must be an integer array of shape"):
            self.client.ingest(self.map, np.zeros((5, 3)), labels=np.zeros(4, dtype=int))
        with self.assertRaisesRegex(ValueError, "not a rotation"):
            self.client.ingest(self.map, np.zeros((5, 3)), T_world_sensor=np.diag([2, 1, 1, 1]))
        with self.assertRaisesRegex(ValueError, "block_size"):
            self.client.ingest(self.map, np.zeros((5, 3)), block_size=0)
        with self.assertRaisesRegex(ValueError, "depth must be 1..16"):
            self.client.query_points(self.map, np.zeros((1, 3)), depth=17)
        with self.assertRaisesRegex(ValueError, "format must be one of"):
            self.client.export(self.map, "obj", "x.obj")


class IngestQueryTest(ClientTestBase):
    def test_hits_occupied_with_their_labels_rays_free(self):
        points, labels, ack = self.ingest_street()
        self.assertEqual(ack.seq, 1)
        self.assertFalse(ack.duplicate)
        self.assertEqual(ack.points_received, len(points))
        info = self.client.get_map(self.map)
        self.assertEqual(info.scans_integrated, 1)
        self.assertGreater(info.nodes, 0)

        r = self.client.query_points(self.map, points)
        self.assertEqual(len(r), len(points))
        self.assertTrue(np.all(r.state == semmap.OCCUPIED),
                        f"{np.sum(r.state != semmap.OCCUPIED)} hit points not occupied")
        self.assertTrue(np.all(r.occupancy > 0.5))
        np.testing.assert_array_equal(r.argmax, labels)
        np.testing.assert_array_equal(r.label_ids[:, 0], labels)
        self.assertTrue(np.all(r.label_probs[:, 0] > 0.5))
        self.assertTrue(np.all(r.depth == 16))
        self.assertEqual(r.label_ids.shape, (len(points), 3))
        self.assertEqual(r.integrated_seq, 1)
        for cls in (ROAD, FACADE, POLE):
            self.assertGreater(np.sum(labels == cls), 50)

        # Along rays to facade points that miss the pole: free between 10 % and 85 % of the way.
        facade = points[(labels == FACADE) & (points[:, 1] < 0)]
        t = np.linspace(0.1, 0.85, 12)[:, None, None]
        ray_points = (SENSOR + t * (facade[None, :, :] - SENSOR)).reshape(-1, 3)
        free = self.client.query_points(self.map, ray_points, batch=1000)
        self.assertTrue(np.all(free.state == semmap.FREE),
                        f"{np.sum(free.state != semmap.FREE)} of {len(ray_points)} not free")
        self.assertTrue(np.all(free.occupancy < 0.5))
        self.assertTrue(np.all(free.argmax == -1))
        # Behind the facade and far away: never observed.
        unknown = self.client.query_points(self.map, [[9.5, 0, 1.5], [50, 50, 50]])
        np.testing.assert_array_equal(unknown.state, [semmap.UNKNOWN, semmap.UNKNOWN])

        empty = self.client.query_points(self.map, np.zeros((0, 3)))
        self.assertEqual(len(empty), 0)
        self.assertEqual(empty.label_ids.shape, (0, 3))
        # A coarser depth answers from a bigger node.
        coarse = self.client.query_points(self.map, points[:10], depth=12)
        self.assertTrue(np.all(coarse.depth <= 12))

    def test_scan_status_and_nonfinite_points(self):
        points, labels = street_scene()
        points = points.copy()
        points[:7] = np.nan
        ack = self.client.ingest(self.map, points, origin=SENSOR, labels=labels,
                                 scan_id="with-nans")
        by_id = self.client.wait_integrated(self.map, scan_id="with-nans")
        self.assertEqual(by_id.seq, ack.seq)
        self.assertEqual(by_id.state, semmap.pb.ScanStatus.STATE_INTEGRATED)
        self.assertEqual(by_id.points_dropped_nonfinite, 7)
        self.assertEqual(by_id.points_used, len(points) - 7)
        by_seq = self.client.scan_status(self.map, seq=ack.seq)
        self.assertEqual(by_seq.state, semmap.pb.ScanStatus.STATE_INTEGRATED)
        with self.assertRaises(semmap.NotFoundError):
            self.client.scan_status(self.map, scan_id="never-sent")

    def test_same_scan_id_returns_the_same_seq(self):
        points, labels, first = self.ingest_street("drive/42")
        second = self.client.ingest(self.map, points, origin=SENSOR, labels=labels,
                                    scan_id="drive/42")
        self.assertEqual(second.seq, first.seq)
        self.assertTrue(second.duplicate)
        other = self.client.ingest(self.map, points[:100], origin=SENSOR, scan_id="drive/43")
        self.assertEqual(other.seq, first.seq + 1)
        self.assertFalse(other.duplicate)
        self.client.wait_integrated(self.map)
        self.assertEqual(self.client.get_map(self.map).scans_acknowledged, 2)

    def test_sensor_frame_points_with_a_4x4_pose(self):
        points, labels = street_scene()
        yaw = np.pi / 2
        T = np.eye(4)
        T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        T[:3, 3] = [10.0, -3.0, 1.5]
        # The scene as the sensor sees it (its points relative to SENSOR, in the sensor frame).
        sensor_pts = (points - SENSOR) @ T[:3, :3]  # R^T (p - s)
        ack = self.client.ingest(self.map, sensor_pts, T_world_sensor=T, labels=labels,
                                 scan_id="posed")
        self.client.wait_integrated(self.map, ack.seq)
        world = sensor_pts @ T[:3, :3].T + T[:3, 3]
        r = self.client.query_points(self.map, world)
        self.assertTrue(np.all(r.state == semmap.OCCUPIED))
        np.testing.assert_array_equal(r.argmax, labels)
        # The untransformed positions were not hit (they lie elsewhere after the pose).
        elsewhere = self.client.query_points(self.map, points[labels == FACADE])
        self.assertFalse(np.any(elsewhere.state == semmap.OCCUPIED))

    def test_probabilities_f64_and_big_blocks(self):
        points, labels = street_scene()
        probs = np.full((len(points), 9), 0.02, dtype=np.float32)
        probs[np.arange(len(points)), labels] = 0.84
        # UTM-sized offsets: doubles keep the points in their voxels.
        offset = np.array([500000.0, 5400000.0, 0.0])
        self.client.create_map("utm", RES, "demo")
        try:
            ack = self.client.ingest("utm", points + offset, origin=SENSOR + offset, probs=probs,
                                     f64=True, block_size=semmap.MAX_BLOCK_POINTS)
            self.client.wait_integrated("utm", ack.seq)
            r = self.client.query_points("utm", points + offset, top_labels=2)
            self.assertTrue(np.all(r.state == semmap.OCCUPIED))
            np.testing.assert_array_equal(r.argmax, labels)
            self.assertEqual(r.label_probs.shape, (len(points), 2))
            self.assertTrue(np.all(r.label_probs[:, 0] > r.label_probs[:, 1]))
        finally:
            self.client.delete_map("utm")

    def test_query_region_pages(self):
        points, labels, _ = self.ingest_street()
        lo, hi = (-1, -5, -1), (10, 5, 4)
        pages = list(self.client.query_region(self.map, lo, hi, exclude_free=True,
                                              page_size=100))
        self.assertGreater(len(pages), 3)
        self.assertTrue(all(len(p) == 100 for p in pages[:-1]))
        self.assertTrue(1 <= len(pages[-1]) <= 100 or len(pages[-1]) == 0)
        self.assertEqual([p.last for p in pages], [False] * (len(pages) - 1) + [True])
        every = semmap.RegionPage.concatenate(pages)
        self.assertTrue(np.all(every.state == semmap.OCCUPIED))
        self.assertTrue(np.all((every.center >= lo) & (every.center <= hi)))
        np.testing.assert_allclose(every.size, RES, rtol=1e-6)
        one = self.client.query_region_all(self.map, lo, hi, exclude_free=True,
                                           page_size=100000)
        self.assertEqual(len(one), len(every))
        # The occupied voxels are exactly the voxels of the hit points.
        keys = {tuple(k) for k in np.floor(points / RES).astype(np.int64)}
        got = {tuple(k) for k in np.floor(every.center / RES).astype(np.int64)}
        self.assertEqual(got, keys)
        # A class filter keeps only that class's voxels.
        facade = self.client.query_region_all(self.map, lo, hi, class_id=FACADE,
                                              min_class_prob=0.5)
        self.assertGreater(len(facade), 0)
        self.assertTrue(np.all(facade.argmax == FACADE))
        self.assertTrue(np.all(facade.argmax_prob >= 0.5))
        self.assertEqual(len(facade), len({tuple(k) for k in np.floor(
            points[labels == FACADE] / RES).astype(np.int64)}))
        # With free voxels there are more.
        with_free = self.client.query_region_all(self.map, lo, hi)
        self.assertGreater(np.sum(with_free.state == semmap.FREE), 0)
        with self.assertRaises(semmap.InvalidArgumentError) as e:
            list(self.client.query_region(self.map, lo, hi, page_size=100001))
        self.assertIn("page_size", e.exception.details)

    def test_export_bt_and_ply(self):
        points, labels, _ = self.ingest_street()
        with tempfile.TemporaryDirectory() as d:
            files = self.client.export(self.map, "bt", os.path.join(d, "street.bt"))
            self.assertEqual(files[0], os.path.join(d, "street.bt"))
            self.assertIn(os.path.join(d, "street.bt.origin.json"), files)
            with open(files[0], "rb") as f:
                self.assertTrue(f.read(64).startswith(b"# Octomap OcTree binary file"))
            self.assertGreater(os.path.getsize(files[0]), 1000)
            with open(os.path.join(d, "street.bt.origin.json")) as f:
                side = json.load(f)
            self.assertEqual(side["format"], "semmap-export-origins")
            self.assertAlmostEqual(side["resolution"], RES)
            self.assertEqual(side["file"], "street.bt")
            self.assertEqual([t["file"] for t in side["tiles"]], ["street.bt"])
            self.assertFalse([n for n in os.listdir(d) if n.endswith(".part")])

            ply = self.client.export(self.map, "ply", os.path.join(d, "voxels.ply"))
            self.assertEqual(ply, [os.path.join(d, "voxels.ply")])
            with open(ply[0], "rb") as f:
                blob = f.read()
            end = blob.index(b"end_header\n") + len(b"end_header\n")
            header = blob[:end].decode("ascii").splitlines()
            self.assertEqual(header[:2], ["ply", "format binary_little_endian 1.0"])
            n = int(next(h for h in header if h.startswith("element vertex")).split()[2])
            self.assertEqual(len(blob), end + 39 * n)
            rows = np.frombuffer(blob[end:], dtype=np.dtype([
                ("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("cls", "<i4"), ("p", "<f4"),
                ("occ", "<f4"), ("rgb", "u1", 3)]))
            centers = np.stack([rows["x"], rows["y"], rows["z"]], axis=1)
            r = self.client.query_points(self.map, centers)
            self.assertTrue(np.all(r.state == semmap.OCCUPIED))
            np.testing.assert_array_equal(rows["cls"], r.argmax)
            self.assertEqual(n, len({tuple(k) for k in np.floor(points / RES).astype(int)}))

            # color_ot, the one spelling; "ot" (the spelling used before) warns and writes the
            # same file.
            ot = self.client.export(self.map, "color_ot", os.path.join(d, "street.ot"))
            with self.assertWarns(DeprecationWarning):
                old = self.client.export(self.map, "ot", os.path.join(d, "old.ot"))
            with open(ot[0], "rb") as f, open(old[0], "rb") as g:
                self.assertEqual(f.read(), g.read())

            # An existing folder: the server's names inside it.
            sub = os.path.join(d, "sub")
            os.mkdir(sub)
            smap = self.client.export(self.map, "smap", sub)
            self.assertEqual(smap, [os.path.join(sub, self.map + ".smap")])
            self.assertGreater(os.path.getsize(smap[0]), 0)

    def test_export_of_a_map_beyond_one_tile(self):
        # A tile spans 65536 voxels per axis (13107.2 m at 0.2 m): two clusters, two tiles.
        rng = np.random.default_rng(5)
        a = rng.uniform(100, 101, size=(200, 3))
        b = a + [13107.2, 0, 0]
        for i, cloud in enumerate((a, b)):
            ack = self.client.ingest(self.map, cloud, scan_id=f"cluster/{i}")  # endpoints only
        self.client.wait_integrated(self.map, ack.seq)
        self.assertEqual(self.client.get_map(self.map).tiles, 2)
        with tempfile.TemporaryDirectory() as d:
            files = self.client.export(self.map, "bt", os.path.join(d, "far.bt"))
            names = [os.path.basename(f) for f in files]
            self.assertEqual(len(names), 3, names)
            self.assertTrue(all(n.startswith("far.tile_") and n.endswith(".bt")
                                for n in names[:2]), names)
            self.assertEqual(names[2], "far.bt.origin.json")
            with open(files[2]) as f:
                side = json.load(f)
            # The sidecar names the files as they were written here.
            self.assertEqual([t["file"] for t in side["tiles"]], names[:2])
            self.assertNotIn("file", side)  # only single-tile exports have it
            self.assertEqual(sorted(os.listdir(d)), sorted(names))

    def test_watch_replays_integrated_scans(self):
        points, labels = street_scene()
        seqs = [self.client.ingest(self.map, points[i::2], origin=SENSOR, labels=labels[i::2],
                                   scan_id=f"half/{i}").seq for i in range(2)]
        self.client.wait_integrated(self.map, seqs[-1])
        events = []
        with self.client.watch(self.map, after_seq=0, timeout_s=20) as stream:
            for ev in stream:
                events.append(ev)
                if len(events) == 2:
                    break
        self.assertEqual([e.seq for e in events], seqs)
        for e in events:
            self.assertEqual(e.state, semmap.pb.ScanStatus.STATE_INTEGRATED)
            self.assertEqual(e.changed_tiles.ndim, 2)
            self.assertEqual(e.changed_tiles.shape[1], 3)
            self.assertGreaterEqual(len(e.changed_tiles), 1)
            self.assertFalse(e.tiles_unknown)  # within the in-memory feed
        # A watch that sees nothing new ends at its deadline without an error.
        self.assertEqual(list(self.client.watch(self.map, after_seq=seqs[-1], timeout_s=0.5)),
                         [])
        # A live watch gets the next scan as it is integrated, and cancel() from another thread
        # ends it.
        live = self.client.watch(self.map, after_seq=seqs[-1], timeout_s=60)
        got = []

        def consume():
            got.extend(live)

        t = threading.Thread(target=consume)
        t.start()
        third = self.client.ingest(self.map, points[:500], origin=SENSOR, scan_id="third").seq
        self.client.wait_integrated(self.map, third)
        deadline = time.monotonic() + 20
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        live.cancel()
        t.join(10)
        self.assertFalse(t.is_alive())
        self.assertEqual([e.seq for e in got], [third])
        with self.assertRaises(semmap.NotFoundError):
            next(iter(self.client.watch("nope")))


class RequestIdTest(ClientTestBase):
    """x-request-id both ways: the client's id reaches the server and comes back; without one the
    server makes one per call; a failed call's exception names its id."""

    def test_request_id_round_trips_and_names_a_failed_call(self):
        with semmap.Client(self.client.address, request_id="notebook-7/run 3") as c:
            c.get_map(self.map)
            self.assertEqual(c.last_request_id, "notebook-7/run 3")
            points, labels = street_scene()
            c.ingest(self.map, points, origin=SENSOR, labels=labels, scan_id="rid/1",
                     block_size=1000)
            self.assertEqual(c.last_request_id, "notebook-7/run 3")
            with self.assertRaises(semmap.NotFoundError) as caught:
                c.get_map("no-such-map")
            self.assertEqual(caught.exception.request_id, "notebook-7/run 3")
            self.assertIn("(request id notebook-7/run 3)", str(caught.exception))
            c.request_id = "second"
            with self.assertRaises(semmap.NotFoundError) as caught:
                c.get_map("no-such-map")
            self.assertEqual(caught.exception.request_id, "second")

        self.client.get_map(self.map)
        made = self.client.last_request_id
        self.assertRegex(made or "", r"^[0-9a-f]{32}$")
        self.client.list_maps()
        self.assertNotEqual(self.client.last_request_id, made)
        with self.assertRaises(semmap.NotFoundError) as caught:
            self.client.get_map("no-such-map")
        self.assertRegex(caught.exception.request_id or "", r"^[0-9a-f]{32}$")

        with self.assertRaisesRegex(ValueError, "request_id must be printable ASCII"):
            semmap.Client(self.client.address, request_id="x" * 129)


if __name__ == "__main__":
    unittest.main()
