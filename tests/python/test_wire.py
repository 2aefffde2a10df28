"""The numpy wire encoder against protobuf's own serialisation (no server needed)."""

import unittest

import numpy as np

import semmap
from semmap import _wire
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
