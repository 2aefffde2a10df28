"""The numpy wire encoder against protobuf's own serialisation (no server needed)."""

import unittest

import numpy as np

import semmap
from semmap import _wire, client
from semmap.v1 import map_service_pb2 as pb


class WireTest(unittest.TestCase):
    def test_point_block_fields_match_protobuf(self):
        rng = np.random.default_rng(7)
        n = 1000
        xyz = rng.normal(scale=100.0, size=(n, 3)).astype(np.float32)
        ids = rng.integers(0, 1 << 32, size=n, dtype=np.uint64)
        ids[:5] = [0, 127, 128, 16383, 16384]
        codes = rng.integers(-(1 << 31), 1 << 31, size=n, dtype=np.int64)
        codes[:4] = [0, -1, 1, -(1 << 31)]
        inten = rng.random(n).astype(np.float32)
        rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)

        expected = pb.PointBlock()
        expected.xyz.extend(xyz.ravel().tolist())
        expected.class_ids.extend(ids.tolist())
        expected.raw_codes.extend(codes.tolist())
        expected.intensity.extend(inten.tolist())
        expected.rgb = rgb.tobytes()

        got = pb.PointBlock()
        got.MergeFromString(
            _wire.packed_float(1, xyz.ravel()) + _wire.packed_uint32(3, ids) +
            _wire.packed_sint32(5, codes) + _wire.packed_float(6, inten) +
            _wire.length_delimited(7, rgb.tobytes()))
        self.assertEqual(got, expected)
        self.assertEqual(got.SerializeToString(), expected.SerializeToString())

    def test_scan_blocks_for_ingest_and_classify_match_protobuf(self):
        # The one block encoder of Client.ingest and Client.classify_scan: each chunk holds the
        # points [lo, hi) with the fields asked for, as protobuf itself would write them.
        rng = np.random.default_rng(3)
        n, block, classes = 25, 10, 3
        xyz = rng.normal(scale=50.0, size=(n, 3))
        probs = rng.random((n, classes)).astype(np.float32)
        inten = rng.random(n).astype(np.float32)
        rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
        cases = [
            (pb.IngestScanChunk, False, pb.LABEL_KIND_PROBABILITIES, probs, None, rgb),
            (pb.ClassifyScanChunk, True, pb.LABEL_KIND_NONE, None, inten, rgb),
        ]
        for chunk_type, f64, kind, labels, intensity, colours in cases:
            got = list(client._point_blocks(chunk_type, xyz, block, f64=f64, kind=kind,
                                            labels=labels, intensity=intensity, rgb=colours))
            self.assertEqual(len(got), 3)
            for i, chunk in enumerate(got):
                lo, hi = i * block, min(n, (i + 1) * block)
                expected = chunk_type()
                points = expected.points
                if f64:
                    points.xyz_f64.extend(xyz[lo:hi].ravel().tolist())
                else:
                    points.xyz.extend(xyz[lo:hi].astype(np.float32).ravel().tolist())
                if labels is not None:
                    points.probabilities.extend(labels[lo:hi].ravel().tolist())
                if intensity is not None:
                    points.intensity.extend(intensity[lo:hi].tolist())
                points.rgb = colours[lo:hi].tobytes()
                self.assertEqual(chunk.SerializeToString(), expected.SerializeToString(),
                                 (chunk_type.__name__, i))

    def test_one_byte_and_multi_byte_varints(self):
        for top in (1, 127, 128, 300, 65535, 1 << 21, (1 << 32) - 1):
            ids = np.arange(0, top + 1, max(1, top // 997), dtype=np.uint64)
            ids[-1] = top
            expected = pb.PointBlock(class_ids=ids.tolist())
            got = pb.PointBlock()
            got.MergeFromString(_wire.packed_uint32(3, ids))
            self.assertEqual(got.SerializeToString(), expected.SerializeToString(), top)

    def test_double_field_and_empty_arrays(self):
        xyz = np.array([1e7 + 0.001, -2.5, np.pi])
        req = pb.QueryPointsRequest(map="m", depth=12)
        req.MergeFromString(_wire.packed_double(2, xyz))
        self.assertEqual(list(req.xyz), xyz.tolist())
        self.assertEqual(req.depth, 12)
        self.assertEqual(_wire.packed_float(1, np.zeros(0)), b"")
        self.assertEqual(_wire.packed_uint32(3, np.zeros(0, dtype=np.uint32)), b"")

    def test_query_answers_decode_like_protobuf(self):
        rng = np.random.default_rng(11)
        n, top = 500, 3
        # Each point carries 0 to top labels; the client pads its rows with -1 and 0.
        counts = rng.integers(0, top + 1, n)
        ids = rng.integers(0, 40000, counts.sum())
        probs = rng.random(counts.sum())
        padded_ids = np.full((n, top), -1)
        padded_probs = np.zeros((n, top), np.float32)
        k = 0
        for i, c in enumerate(counts):
            padded_ids[i, :c] = ids[k:k + c]
            padded_probs[i, :c] = np.float32(probs[k:k + c])
            k += c
        resp = pb.QueryPointsResponse(
            state=rng.integers(0, 3, n).tolist(), occupancy=rng.random(n).tolist(),
            argmax=rng.integers(-1, 300, n).tolist(), entropy=rng.random(n).tolist(),
            depth=rng.integers(1, 17, n).tolist(),
            label_ids=ids.tolist(), label_probs=probs.tolist(), label_counts=counts.tolist(),
            top_labels=top, integrated_seq=(1 << 40) + 3)
        raw = resp.SerializeToString()
        # The same message with `state` unpacked (valid protobuf, not what the server writes)
        # goes through the fallback parser.
        unpacked = pb.QueryPointsResponse()
        unpacked.CopyFrom(resp)
        del unpacked.state[:]
        unpacked_raw = b"".join(_wire._varint(1 << 3) + _wire._varint(v) for v in resp.state)
        unpacked_raw += unpacked.SerializeToString()
        for blob in (raw, unpacked_raw):
            r = client._points_result(blob, n)
            np.testing.assert_array_equal(r.state, list(resp.state))
            np.testing.assert_array_equal(r.argmax, list(resp.argmax))
            np.testing.assert_array_equal(r.depth, list(resp.depth))
            np.testing.assert_array_equal(r.label_ids, padded_ids)
            np.testing.assert_array_equal(r.occupancy, np.float32(list(resp.occupancy)))
            np.testing.assert_array_equal(r.entropy, np.float32(list(resp.entropy)))
            np.testing.assert_array_equal(r.label_probs, padded_probs)
            self.assertEqual(r.label_ids.shape, (n, top))
            self.assertEqual(r.integrated_seq, (1 << 40) + 3)
        with self.assertRaises(semmap.SemmapError):
            client._points_result(raw, n + 1)  # answers for fewer points than asked
        broken = pb.QueryPointsResponse()
        broken.CopyFrom(resp)
        broken.label_counts[0] = top + 1  # more labels than top_labels
        with self.assertRaises(semmap.SemmapError):
            client._points_result(broken.SerializeToString(), n)

        m = 300
        page = pb.QueryRegionPage(
            center=rng.normal(size=3 * m).tolist(), size=rng.random(m).tolist(),
            state=rng.integers(0, 3, m).tolist(), occupancy=rng.random(m).tolist(),
            argmax=rng.integers(-1, 20, m).tolist(), argmax_prob=rng.random(m).tolist(),
            last=True, integrated_seq=9)
        p = client._region_page(page.SerializeToString())
        np.testing.assert_array_equal(p.center.ravel(), list(page.center))
        np.testing.assert_array_equal(p.argmax, list(page.argmax))
        np.testing.assert_array_equal(p.state, list(page.state))
        np.testing.assert_array_equal(p.size, np.float32(list(page.size)))
        self.assertTrue(p.last)
        self.assertEqual(p.integrated_seq, 9)
        empty = client._region_page(pb.QueryRegionPage(last=True).SerializeToString())
        self.assertEqual(len(empty), 0)
        self.assertEqual(empty.center.shape, (0, 3))

    def test_a_4x4_pose_travels_as_its_exact_matrix(self):
        c, s = np.cos(0.3), np.sin(0.3)
        T = np.array([[c, -s, 0, 1.25], [s, c, 0, -7.5], [0, 0, 1, 0.1], [0, 0, 0, 1]])
        p = client._pose(T)
        self.assertEqual(list(p.matrix), [float(v) for v in T[:3].reshape(-1)])
        self.assertFalse(p.HasField("translation"))
        self.assertEqual((p.qx, p.qy, p.qz, p.qw), (0, 0, 0, 0))
        # The (translation, quaternion) form stays as it is, for clients that have one.
        q = client._pose(((1, 2, 3), (0, 0, 0, 1)))
        self.assertEqual(len(q.matrix), 0)
        self.assertEqual((q.translation.x, q.qw), (1, 1))
        bad_row = T.copy()
        bad_row[3, 3] = 1 + 1e-12
        with self.assertRaisesRegex(ValueError, r"the last row must be \[0, 0, 0, 1\]"):
            client._pose(bad_row)
        scaled = T.copy()
        scaled[:3, :3] *= 1 + 1e-4
        with self.assertRaisesRegex(ValueError, "not a rotation .* the limit is 1e-05"):
            client._pose(scaled)
        reflection = np.diag([1.0, 1.0, -1.0, 1.0])
        with self.assertRaisesRegex(ValueError, "not a rotation"):
            client._pose(reflection)

    def test_quaternion_from_rotation(self):
        rng = np.random.default_rng(3)
        for _ in range(200):
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            x, y, z, w = q
            R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                          [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                          [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
            got = semmap.quaternion_from_rotation(R)
            # q and -q are the same rotation.
            self.assertLess(min(np.abs(got - q).max(), np.abs(got + q).max()), 1e-9)


if __name__ == "__main__":
    unittest.main()
