"""A client for semmapd's ``semmap.v1.MapService`` that speaks numpy arrays.

Metadata (MapInfo, ScanStatus) comes back as the generated protobuf messages; bulk data (points,
labels, query answers) goes in and out as numpy arrays. Every failed call raises a
:class:`~semmap.errors.SemmapError` carrying the gRPC status code and the server's message.
"""

import collections
import dataclasses
import json
import os
import time
import uuid
import warnings
from typing import Iterator, List, Optional, Sequence, Union

import grpc
import numpy as np

from semmap import _wire
from semmap.errors import SemmapError, UnavailableError, from_rpc_error, retry_after_ms
from semmap.errors import request_id as _trailing_request_id

try:
    from semmap.v1 import map_service_pb2 as pb
    from semmap.v1 import map_service_pb2_grpc as pb_grpc
except ImportError as e:  # pragma: no cover - depends on the installation
    raise ImportError(
        "semmap's generated gRPC modules (semmap/v1/map_service_pb2.py) are missing: build the "
        "semmap_python target and put <build>/clients/python/gen on PYTHONPATH beside "
        "clients/python (docs/python.md)") from e

# The server's default per-block limit (--max-points-per-block).
MAX_BLOCK_POINTS = 1 << 18
# The server's limit of points per QueryPoints call.
MAX_QUERY_POINTS = 1_000_000
# 65535 in class_ids means "no label".
NO_LABEL = 0xFFFF

UNKNOWN = pb.VOXEL_STATE_UNKNOWN
FREE = pb.VOXEL_STATE_FREE
OCCUPIED = pb.VOXEL_STATE_OCCUPIED

_FUSION = {
    "bayesian": pb.FUSION_RULE_BAYESIAN,
    "max_confidence": pb.FUSION_RULE_MAX_CONFIDENCE,
    "counting": pb.FUSION_RULE_COUNTING,
}
_LAYOUT = {"top_k": pb.PAYLOAD_LAYOUT_TOP_K, "full": pb.PAYLOAD_LAYOUT_FULL}
_INNER_OCCUPANCY = {"max": pb.INNER_OCCUPANCY_RULE_MAX, "mean": pb.INNER_OCCUPANCY_RULE_MEAN}
_INNER_LABELS = {"product": pb.INNER_LABEL_RULE_PRODUCT, "max": pb.INNER_LABEL_RULE_MAX}
# The spellings the C++ CLI used before the one spelling (docs/api.md "Parameters"): still
# accepted, with a DeprecationWarning.
_DEPRECATED_SPELLINGS = {
    "fusion": {"max": "max_confidence", "max-confidence": "max_confidence"},
    "layout": {"topk": "top_k"},
    "format": {"ot": "color_ot", "color-ot": "color_ot"},
}
_EXPORT = {
    "bt": (pb.EXPORT_FORMAT_BT, ".bt"),
    "color_ot": (pb.EXPORT_FORMAT_COLOR_OT, ".ot"),
    "ply": (pb.EXPORT_FORMAT_PLY, ".ply"),
    "pcd": (pb.EXPORT_FORMAT_PCD, ".pcd"),
    "smap": (pb.EXPORT_FORMAT_SMAP, ".smap"),
}


@dataclasses.dataclass(frozen=True)
class IngestResult:
    """The acknowledgement of one scan: it is journaled (durable), not yet integrated."""

    seq: int  # the scan's sequence number in the map's journal
    duplicate: bool  # the scan id was acknowledged before; seq is the original one
    points_received: int
    attempts: int  # 1 + the RESOURCE_EXHAUSTED retries it took
    # The model that labels the scan before it is fused (sent without labels to a map with a
    # model); empty when the scan is fused as sent.
    classified_by: str = ""
    # Points whose raw code the map's schema neither maps nor ignores (they update occupancy
    # only); a scan where they are most of the labelled points is refused (InvalidArgumentError).
    points_unmapped_label: int = 0


@dataclasses.dataclass
class ClassifyResult:
    """ClassifyScan's answer, one row per point sent (in order)."""

    labels: np.ndarray  # (N,) int32 class id, -1 for a point with NaN/Inf coordinates
    confidence: np.ndarray  # (N,) float32 probability of that class (0 for those)
    probabilities: Optional[np.ndarray]  # (N, C) float32 with probabilities=True, else None
    schema: "pb.LabelSchema"  # the model's classes

    def __len__(self) -> int:
        return len(self.labels)


@dataclasses.dataclass
class PointsResult:
    """QueryPoints' answers, one row per query point."""

    state: np.ndarray  # (N,) uint8: UNKNOWN, FREE or OCCUPIED
    occupancy: np.ndarray  # (N,) float32 probability
    argmax: np.ndarray  # (N,) int32 class id, -1 without labels
    entropy: np.ndarray  # (N,) float32
    depth: np.ndarray  # (N,) uint8 depth of the node that answered
    label_ids: np.ndarray  # (N, K) int32, -1 where a voxel has fewer classes
    label_probs: np.ndarray  # (N, K) float32, 0 where label_ids is -1
    integrated_seq: int  # the (oldest) map state the answers come from

    def __len__(self) -> int:
        return len(self.state)


@dataclasses.dataclass
class RegionPage:
    """One page of QueryRegion voxels (or several pages concatenated)."""

    center: np.ndarray  # (M, 3) float64 voxel centres, metres
    size: np.ndarray  # (M,) float32 edge lengths, metres
    state: np.ndarray  # (M,) uint8
    occupancy: np.ndarray  # (M,) float32
    argmax: np.ndarray  # (M,) int32, -1 without labels
    argmax_prob: np.ndarray  # (M,) float32
    last: bool
    integrated_seq: int

    def __len__(self) -> int:
        return len(self.state)

    @staticmethod
    def concatenate(pages: Sequence["RegionPage"]) -> "RegionPage":
        if not pages:
            raise ValueError("no pages to concatenate")
        cat = lambda name: np.concatenate([getattr(p, name) for p in pages])
        return RegionPage(
            center=cat("center").reshape(-1, 3), size=cat("size"), state=cat("state"),
            occupancy=cat("occupancy"), argmax=cat("argmax"), argmax_prob=cat("argmax_prob"),
            last=pages[-1].last, integrated_seq=pages[0].integrated_seq)


@dataclasses.dataclass
class MapEvent:
    """One integrated (or failed) scan from WatchMap."""

    seq: int
    client_scan_id: str
    state: int  # pb.ScanStatus.STATE_INTEGRATED or STATE_FAILED
    changed_tiles: np.ndarray  # (T, 3) int32 tile keys
    # The event came from the journal (older than the server's in-memory feed, e.g. from before
    # a restart): the tiles it changed are not known and changed_tiles is empty.
    tiles_unknown: bool = False


def _array(values, dtype, n=None) -> np.ndarray:
    """A numpy array from a repeated field."""
    count = len(values) if n is None else n
    return np.fromiter(values, dtype=dtype, count=count)


def _enum(value, table: dict, field: str) -> int:
    if isinstance(value, str):
        key = value.lower()
        now = _DEPRECATED_SPELLINGS.get(field, {}).get(key)
        if now is not None:
            warnings.warn(f"{field}={value!r} is deprecated, use {now!r}", DeprecationWarning,
                          stacklevel=3)
            key = now
        if key not in table:
            raise ValueError(f"{field} must be one of {sorted(table)} (got {value!r})")
        return table[key]
    return int(value)


def _points3(values, field: str, dtype) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{field} must have shape (N, 3), got {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ValueError(f"{field} must be numeric, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=dtype)


def _vec3(v, field: str) -> "pb.Vec3":
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise ValueError(f"{field} must hold 3 values (x, y, z), got {np.asarray(v).shape}")
    return pb.Vec3(x=float(a[0]), y=float(a[1]), z=float(a[2]))


def quaternion_from_rotation(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (x, y, z, w) of a 3x3 rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=np.float64)
    trace = R[0, 0] + R[1, 1] + R[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q)


# How far the 3x3 block of a matrix pose may be from a rotation (the server's limit): every entry
# of R^T R - I and det(R) - 1 within this.
POSE_ROTATION_TOLERANCE = 1e-5


def _pose(T, field: str = "T_world_sensor") -> "pb.Pose":
    """A Pose from a 4x4 rigid transform, a (translation, quaternion xyzw) pair, or a Pose.

    A 4x4 matrix is checked here (finite, a rotation within POSE_ROTATION_TOLERANCE, last row
    0 0 0 1) and sent as its row-major 3x4 ``Pose.matrix``: the server applies exactly these
    doubles, so the map equals one built offline with the same matrix. A quaternion given
    explicitly is sent as it is, and the server checks it (|q| = 1 within 1e-3).
    """
    if isinstance(T, pb.Pose):
        return T
    if isinstance(T, (tuple, list)) and len(T) == 2:
        t = _vec3(T[0], field + " translation")
        q = np.asarray(T[1], dtype=np.float64).reshape(-1)
        if q.shape != (4,):
            raise ValueError(f"{field} quaternion must hold 4 values (x, y, z, w)")
        return pb.Pose(translation=t, qx=q[0], qy=q[1], qz=q[2], qw=q[3])
    M = np.asarray(T, dtype=np.float64)
    if M.shape != (4, 4):
        raise ValueError(
            f"{field} must be a 4x4 matrix or (translation, quaternion xyzw), got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{field} holds NaN or Inf")
    R = M[:3, :3]
    off = np.abs(R.T @ R - np.eye(3)).max()
    det = np.linalg.det(R)
    if off > POSE_ROTATION_TOLERANCE or abs(det - 1.0) > POSE_ROTATION_TOLERANCE:
        raise ValueError(f"{field}: the upper-left 3x3 block is not a rotation (largest entry of "
                         f"R^T R - I {off:.3g}, det {det:.6g}; the limit is "
                         f"{POSE_ROTATION_TOLERANCE})")
    if not np.array_equal(M[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{field}: the last row must be [0, 0, 0, 1]")
    return pb.Pose(matrix=[float(v) for v in M[:3, :].reshape(-1)])


def _per_point_extras(n: int, intensity, rgb):
    """``intensity`` as float32 of shape (N,) and ``rgb`` as contiguous uint8 of shape (N, 3), each
    None when not given; ValueError naming the argument for another shape."""
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float32)
        if intensity.shape != (n,):
            raise ValueError(f"intensity must have shape ({n},), got {intensity.shape}")
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise ValueError(f"rgb must have shape ({n}, 3), got {rgb.shape}")
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    return intensity, rgb


def _point_blocks(chunk_type, xyz: np.ndarray, block_size: int, *, f64: bool, kind: int,
                  labels: Optional[np.ndarray], intensity: Optional[np.ndarray],
                  rgb: Optional[np.ndarray]):
    """The scan's points as chunks of ``chunk_type`` (IngestScanChunk, ClassifyScanChunk), each
    holding one PointBlock (field 2 of both) of at most ``block_size`` points: coordinates as
    doubles (``f64``) or floats, the labels of ``kind`` (class ids, probabilities of shape (N, C),
    raw codes), intensity and rgb when given. The blocks' bytes are written with numpy
    (``_wire``) and parsed once by protobuf, in the field order of PointBlock."""
    n = xyz.shape[0]
    for lo in range(0, n, block_size):
        hi = min(n, lo + block_size)
        data = (_wire.packed_double(2, xyz[lo:hi].reshape(-1)) if f64
                else _wire.packed_float(1, xyz[lo:hi].reshape(-1)))
        if kind == pb.LABEL_KIND_CLASS_IDS:
            data += _wire.packed_uint32(3, labels[lo:hi])
        elif kind == pb.LABEL_KIND_PROBABILITIES:
            data += _wire.packed_float(4, labels[lo:hi].reshape(-1))
        elif kind == pb.LABEL_KIND_RAW_CODES:
            data += _wire.packed_sint32(5, labels[lo:hi])
        if intensity is not None:
            data += _wire.packed_float(6, intensity[lo:hi])
        if rgb is not None:
            data += _wire.length_delimited(7, rgb[lo:hi].tobytes())
        chunk = chunk_type()
        chunk.MergeFromString(_wire.length_delimited(2, data))
        yield chunk


_POINTS_FIELDS = {1: "uint", 2: "<f4", 3: "int32", 4: "<f4", 5: "uint", 6: "uint", 7: "<f4",
                  10: "uint"}
_REGION_FIELDS = {1: "<f8", 2: "<f4", 3: "uint", 4: "<f4", 5: "int32", 6: "<f4"}


def _points_result(raw: bytes, n: int) -> PointsResult:
    """A QueryPointsResponse's bytes as numpy arrays."""
    try:
        f = _wire.decode(raw, _POINTS_FIELDS, (8, 9))
        top = int(f[8])
        arrays = [f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[10]]
    except _wire.WireError:  # not the packed encoding the server writes: the generic parser
        r = pb.QueryPointsResponse.FromString(raw)
        top = r.top_labels
        ints = [_array(x, np.int64) for x in (r.state, r.argmax, r.depth, r.label_ids,
                                              r.label_counts)]
        arrays = [ints[0], _array(r.occupancy, np.float32), ints[1],
                  _array(r.entropy, np.float32), ints[2], ints[3],
                  _array(r.label_probs, np.float32), ints[4]]
        f = {9: r.integrated_seq}
    state, occupancy, argmax, entropy, depth, ids, probs, counts = arrays
    for name, a, want in (("state", state, n), ("occupancy", occupancy, n), ("argmax", argmax, n),
                          ("entropy", entropy, n), ("depth", depth, n),
                          ("label_counts", counts, n)):
        if len(a) != want:
            raise SemmapError(grpc.StatusCode.DATA_LOSS,
                              f"QueryPoints answered {len(a)} {name} values for {n} points",
                              "QueryPoints")
    counts = counts.astype(np.int64)
    if np.any(counts > top) or len(ids) != counts.sum() or len(probs) != len(ids):
        raise SemmapError(grpc.StatusCode.DATA_LOSS,
                          f"QueryPoints answered {len(ids)} label ids and {len(probs)} "
                          f"probabilities for label counts summing to {counts.sum()} "
                          f"(at most {top} a point)", "QueryPoints")
    # The wire sends only the labels that exist; the result pads each row to top_labels with
    # class -1 and probability 0.
    label_ids = np.full((n, top), -1, np.int32)
    label_probs = np.zeros((n, top), np.float32)
    rows = np.repeat(np.arange(n), counts)
    cols = np.arange(len(ids)) - np.repeat(np.cumsum(counts) - counts, counts)
    label_ids[rows, cols] = ids
    label_probs[rows, cols] = probs
    return PointsResult(
        state=state.astype(np.uint8), occupancy=occupancy.astype(np.float32),
        argmax=argmax.astype(np.int32), entropy=entropy.astype(np.float32),
        depth=depth.astype(np.uint8), label_ids=label_ids, label_probs=label_probs,
        integrated_seq=int(f[9]))


def _region_page(raw: bytes) -> RegionPage:
    """A QueryRegionPage's bytes as numpy arrays."""
    try:
        f = _wire.decode(raw, _REGION_FIELDS, (7, 8))
    except _wire.WireError:
        p = pb.QueryRegionPage.FromString(raw)
        f = {1: _array(p.center, np.float64), 2: _array(p.size, np.float32),
             3: _array(p.state, np.int64), 4: _array(p.occupancy, np.float32),
             5: _array(p.argmax, np.int32), 6: _array(p.argmax_prob, np.float32),
             7: p.last, 8: p.integrated_seq}
    m = len(f[3])
    if len(f[1]) != 3 * m or any(len(f[k]) != m for k in (2, 4, 5, 6)):
        raise SemmapError(grpc.StatusCode.DATA_LOSS, "a QueryRegion page has arrays of "
                          "different lengths", "QueryRegion")
    return RegionPage(center=f[1].reshape(m, 3), size=f[2], state=f[3].astype(np.uint8),
                      occupancy=f[4], argmax=f[5].astype(np.int32), argmax_prob=f[6],
                      last=bool(f[7]), integrated_seq=int(f[8]))


class _CallDetails(
        collections.namedtuple("_CallDetails", ("method", "timeout", "metadata", "credentials",
                                                "wait_for_ready", "compression")),
        grpc.ClientCallDetails):
    pass


class _BearerToken(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                   grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds ``authorization: Bearer TOKEN`` to every call of a channel.

    An interceptor rather than ``grpc.access_token_call_credentials``, which gRPC refuses on a
    plaintext channel: a token over plaintext to a server on loopback is a supported set-up.
    """

    def __init__(self, token: str):
        self._header = ("authorization", "Bearer " + token)

    def _with_token(self, d):
        return _CallDetails(d.method, d.timeout, list(d.metadata or ()) + [self._header],
                            d.credentials, d.wait_for_ready, getattr(d, "compression", None))

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._with_token(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._with_token(details), request)

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return continuation(self._with_token(details), request_iterator)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        return continuation(self._with_token(details), request_iterator)


def _request_id_of(call) -> Optional[str]:
    """The ``x-request-id`` the server returned in the trailers of the finished ``call``.

    Only the trailers: the server sends the id there too, and a finished call's
    ``initial_metadata()`` blocks forever when none arrived (a watch cancelled before its first
    event). A call and an RpcError read theirs alike."""
    return _trailing_request_id(call)


def _check_request_id(request_id: Optional[str]) -> Optional[str]:
    if request_id is None or request_id == "":
        return None
    if (not isinstance(request_id, str) or len(request_id) > 128
            or any(not " " <= c <= "~" for c in request_id)):
        raise ValueError("request_id must be printable ASCII of 1 to 128 characters, got "
                         f"{request_id!r:.80}")
    return request_id


class _RequestId(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
                 grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Sends the client's ``request_id`` (when set) as ``x-request-id`` and keeps the id the
    server returned for each call as the client's ``last_request_id``."""

    def __init__(self, client: "Client"):
        self._client = client

    def _details(self, d):
        rid = self._client.request_id
        if not rid:
            return d
        return _CallDetails(d.method, d.timeout, list(d.metadata or ()) + [("x-request-id", rid)],
                            d.credentials, d.wait_for_ready, d.compression)

    def _watch(self, call):
        sent = self._client.request_id

        def done(c):
            self._client.last_request_id = _request_id_of(c) or sent

        add = getattr(call, "add_done_callback", None)
        if add is not None:
            add(done)
        return call

    def intercept_unary_unary(self, continuation, details, request):
        return self._watch(continuation(self._details(details), request))

    def intercept_unary_stream(self, continuation, details, request):
        return self._watch(continuation(self._details(details), request))

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return self._watch(continuation(self._details(details), request_iterator))

    def intercept_stream_stream(self, continuation, details, request_iterator):
        return self._watch(continuation(self._details(details), request_iterator))


def _pem(value, what: str) -> Optional[bytes]:
    """PEM bytes from bytes (the PEM itself) or a path; None stays None."""
    if value is None:
        return None
    if isinstance(value, bytes):
        return value
    try:
        with open(os.fspath(value), "rb") as f:
            return f.read()
    except OSError as e:
        raise ValueError(f"{what}: cannot read {value!r}: {e.strerror}") from None


def _rename_in_sidecar(path: str, renamed: dict) -> None:
    """Points an export's ``.origin.json`` sidecar at the files' local names."""
    with open(path, encoding="utf-8") as f:
        side = json.load(f)
    if "file" in side:
        side["file"] = renamed.get(side["file"], side["file"])
    for tile in side.get("tiles", []):
        tile["file"] = renamed.get(tile["file"], tile["file"])
    with open(path, "w", encoding="utf-8") as f:
        json.dump(side, f, indent=2)
        f.write("\n")


class Client:
    """A connection to one semmapd.

    Args:
      address: ``HOST:PORT`` of the server (``localhost:50051``).
      timeout_s: default deadline of every call (None: none); streaming calls get it too, except
        ``watch``.
      channel: an existing ``grpc.Channel`` to use instead of opening one (``token`` still
        applies to it; the ``tls_*`` arguments do not).
      token: a bearer token for a server started with ``--auth-tokens``; sent as
        ``authorization: Bearer TOKEN`` on every call.
      tls_ca: the CA certificates (a PEM file's path, or its bytes) that verify a server started
        with ``--tls-cert``; the channel is then TLS, and the server's certificate must name the
        host of ``address``.
      tls_cert, tls_key: a client certificate and its key (paths or PEM bytes), for a server
        started with ``--tls-client-ca``; need ``tls_ca``.
      request_id: sent as ``x-request-id`` on every call (printable ASCII, at most 128
        characters), so that the server's log lines of these calls name it; None: the server
        makes one per call. The attribute ``request_id`` may be changed between calls.

    After each call, ``last_request_id`` is the id the server returned for it (the one it logged
    the call under); a ``SemmapError`` carries the id of its call as ``request_id``.

    The client is thread-safe as far as gRPC channels are (calls may run concurrently). Use it as
    a context manager or call ``close()``.
    """

    def __init__(self, address: str, timeout_s: Optional[float] = 60.0,
                 channel: Optional[grpc.Channel] = None, token: Optional[str] = None,
                 tls_ca=None, tls_cert=None, tls_key=None, request_id: Optional[str] = None):
        self.address = address
        self.timeout_s = timeout_s
        self.request_id = _check_request_id(request_id)
        self.last_request_id: Optional[str] = None
        if (tls_cert is None) != (tls_key is None):
            raise ValueError("tls_cert and tls_key go together")
        if tls_cert is not None and tls_ca is None:
            raise ValueError("tls_cert needs tls_ca (a client certificate is TLS)")
        if channel is not None and tls_ca is not None:
            raise ValueError("give tls_ca when the client opens its channel, not with channel=")
        self._own_channel = channel is None
        if channel is None:
            options = [("grpc.max_receive_message_length", 512 << 20),
                       ("grpc.max_send_message_length", 512 << 20)]
            if tls_ca is not None:
                credentials = grpc.ssl_channel_credentials(
                    root_certificates=_pem(tls_ca, "tls_ca"),
                    private_key=_pem(tls_key, "tls_key"),
                    certificate_chain=_pem(tls_cert, "tls_cert"))
                channel = grpc.secure_channel(address, credentials, options=options)
            else:
                channel = grpc.insecure_channel(address, options=options)
        self._raw_channel = channel
        if token:
            channel = grpc.intercept_channel(channel, _BearerToken(token))
        channel = grpc.intercept_channel(channel, _RequestId(self))
        self._channel = channel
        self._stub = pb_grpc.MapServiceStub(self._channel)
        # The bulk answers arrive as bytes and are decoded into numpy arrays (_wire.decode).
        self._query_points_raw = self._channel.unary_unary(
            "/semmap.v1.MapService/QueryPoints",
            request_serializer=pb.QueryPointsRequest.SerializeToString)
        self._query_region_raw = self._channel.unary_stream(
            "/semmap.v1.MapService/QueryRegion",
            request_serializer=pb.QueryRegionRequest.SerializeToString)
        self._classify_raw = self._channel.stream_stream(
            "/semmap.v1.MapService/ClassifyScan",
            request_serializer=pb.ClassifyScanChunk.SerializeToString)

    def close(self) -> None:
        if self._own_channel:
            self._raw_channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Blocks until the channel is connected; raises UnavailableError otherwise."""
        try:
            grpc.channel_ready_future(self._channel).result(timeout=timeout_s)
        except grpc.FutureTimeoutError:
            raise UnavailableError(grpc.StatusCode.UNAVAILABLE,
                              f"no server at {self.address} after {timeout_s} s",
                              "connect") from None

    def _call(self, method: str, request, timeout_s=None):
        try:
            return getattr(self._stub, method)(
                request, timeout=self.timeout_s if timeout_s is None else timeout_s)
        except grpc.RpcError as e:
            raise from_rpc_error(e, method, self.request_id) from None

    # ---- maps ----------------------------------------------------------------------------

    def create_map(self, name: str, resolution_m: float, label_schema: Union[str, dict] = "demo",
                   *, fusion="bayesian", layout="top_k", top_k: int = 0,
                   max_range_m: float = 0.0, inner_occupancy="max",
                   inner_labels="product", model: str = "") -> "pb.MapInfo":
        """Creates a map; returns its MapInfo.

        ``label_schema`` is a built-in name (``demo``, ``semantickitti``, ``oakland5``, ...) or a
        schema as a dict / JSON string (docs/formats.md). Enumerations take their lower-case
        names (``fusion="max_confidence"``) or the proto's values. ``model`` names a model of the
        server (``upload_model``) whose classes are the schema's: scans sent without labels are
        classified with it before they are fused.
        """
        if isinstance(label_schema, dict):
            label_schema = json.dumps(label_schema)
        config = pb.MapConfig(
            resolution_m=float(resolution_m), label_schema=label_schema,
            fusion=_enum(fusion, _FUSION, "fusion"), layout=_enum(layout, _LAYOUT, "layout"),
            top_k=int(top_k), max_range_m=float(max_range_m),
            inner_occupancy=_enum(inner_occupancy, _INNER_OCCUPANCY, "inner_occupancy"),
            inner_labels=_enum(inner_labels, _INNER_LABELS, "inner_labels"), model=model)
        return self._call("CreateMap", pb.CreateMapRequest(name=name, config=config))

    def get_map(self, name: str) -> "pb.MapInfo":
        return self._call("GetMap", pb.GetMapRequest(name=name))

    def list_maps(self) -> List["pb.MapInfo"]:
        return list(self._call("ListMaps", pb.ListMapsRequest()).maps)

    def delete_map(self, name: str) -> None:
        self._call("DeleteMap", pb.DeleteMapRequest(name=name))

    # ---- scans ---------------------------------------------------------------------------

    def ingest(self, map: str, points: np.ndarray, *, origin=None, T_world_sensor=None,
               labels: Optional[np.ndarray] = None, probs: Optional[np.ndarray] = None,
               raw_codes: Optional[np.ndarray] = None, intensity: Optional[np.ndarray] = None,
               rgb: Optional[np.ndarray] = None, scan_id: Optional[str] = None,
               timestamp_s: float = 0.0, no_raycast: bool = False, f64: bool = False,
               block_size: int = 65536, max_retries: int = 20,
               timeout_s: Optional[float] = None) -> IngestResult:
        """Streams one scan (header, then blocks of ``block_size`` points); returns once the
        server has journaled it.

        Args:
          points: (N, 3) coordinates; in the sensor frame with ``T_world_sensor``, in the world
            frame otherwise. NaN/Inf rows are dropped (and counted) by the server.
          origin: the sensor origin (3,) in the world frame, for world-frame points.
          T_world_sensor: a 4x4 rigid transform (sent as its exact matrix),
            ``(translation, quaternion_xyzw)``, or a Pose. Neither origin nor pose: endpoints
            only.
          labels: (N,) class ids of the map's schema (negative or 65535: none).
          probs: (N, C) class distributions over the schema's C classes.
          raw_codes: (N,) dataset codes mapped by the schema's code table.
          intensity: (N,) floats; rgb: (N, 3) uint8.
          scan_id: the client scan id; unique per map. A repeated id is acknowledged with the
            original sequence number and never fused twice. Default: a random UUID.
          f64: send coordinates as doubles (UTM-sized coordinates keep millimetres).
          block_size: points per PointBlock, 1 .. the server's --max-points-per-block.
          max_retries: RESOURCE_EXHAUSTED (ingest queue full) is retried this often, waiting
            the server's ``retry-after-ms`` each time; then ResourceExhaustedError is raised.
        """
        xyz = _points3(points, "points", np.float64 if f64 else np.float32)
        n = xyz.shape[0]
        if n == 0:
            raise ValueError("points is empty: a scan needs at least one point")
        if not 1 <= block_size <= MAX_BLOCK_POINTS:
            raise ValueError(f"block_size must be 1..{MAX_BLOCK_POINTS} (got {block_size})")
        if origin is not None and T_world_sensor is not None:
            raise ValueError("give origin (world-frame points) or T_world_sensor (sensor-frame "
                             "points), not both")
        given = [k for k, v in (("labels", labels), ("probs", probs), ("raw_codes", raw_codes))
                 if v is not None]
        if len(given) > 1:
            raise ValueError(f"give at most one of labels, probs, raw_codes (got {given})")
        kind, lab = pb.LABEL_KIND_NONE, None
        if labels is not None:
            kind = pb.LABEL_KIND_CLASS_IDS
            lab = np.asarray(labels)
            if lab.shape != (n,) or not np.issubdtype(lab.dtype, np.integer):
                raise ValueError(f"labels must be an integer array of shape ({n},), got "
                                 f"{lab.dtype} {lab.shape}")
            if lab.size and lab.max() > NO_LABEL:
                raise ValueError(f"labels: id {int(lab.max())} exceeds 65535")
            lab = np.where(lab < 0, NO_LABEL, lab).astype(np.uint32)
        elif probs is not None:
            kind = pb.LABEL_KIND_PROBABILITIES
            lab = np.asarray(probs, dtype=np.float32)
            if lab.ndim != 2 or lab.shape[0] != n:
                raise ValueError(f"probs must have shape ({n}, C), got {lab.shape}")
        elif raw_codes is not None:
            kind = pb.LABEL_KIND_RAW_CODES
            lab = np.asarray(raw_codes)
            if lab.shape != (n,) or not np.issubdtype(lab.dtype, np.integer):
                raise ValueError(f"raw_codes must be an integer array of shape ({n},)")
            if lab.size and (lab.min() < -(1 << 31) or lab.max() >= (1 << 31)):
                raise ValueError("raw_codes must fit in int32")
        intensity, rgb = _per_point_extras(n, intensity, rgb)

        header = pb.ScanHeader(map=map, client_scan_id=scan_id or str(uuid.uuid4()),
                               timestamp_s=float(timestamp_s), labels=kind, num_points=n,
                               no_raycast=no_raycast)
        if T_world_sensor is not None:
            header.T_world_sensor.CopyFrom(_pose(T_world_sensor))
        elif origin is not None:
            header.sensor_origin.CopyFrom(_vec3(origin, "origin"))

        # Blocks are encoded once and replayed on every attempt.
        blocks = list(_point_blocks(pb.IngestScanChunk, xyz, block_size, f64=f64, kind=kind,
                                    labels=lab,
                                    intensity=intensity, rgb=rgb))

        def chunks():
            yield pb.IngestScanChunk(header=header)
            yield from blocks

        attempt = 0
        while True:
            attempt += 1
            try:
                resp = self._stub.IngestScan(
                    chunks(), timeout=self.timeout_s if timeout_s is None else timeout_s)
                return IngestResult(seq=resp.seq, duplicate=resp.duplicate,
                                    points_received=resp.points_received, attempts=attempt,
                                    classified_by=resp.classified_by,
                                    points_unmapped_label=resp.points_unmapped_label)
            except grpc.RpcError as e:
                if (e.code() != grpc.StatusCode.RESOURCE_EXHAUSTED or attempt > max_retries):
                    raise from_rpc_error(e, "IngestScan", self.request_id) from None
                wait_ms = retry_after_ms(e)
                time.sleep((wait_ms if wait_ms is not None else 500) / 1000.0)

    def scan_status(self, map: str, seq: Optional[int] = None,
                    scan_id: Optional[str] = None) -> "pb.ScanStatus":
        """The state (QUEUED, INTEGRATED, FAILED) and point counts of one scan, by seq or id."""
        if (seq is None) == (scan_id is None):
            raise ValueError("give exactly one of seq and scan_id")
        req = (pb.GetScanStatusRequest(map=map, seq=seq) if seq is not None
               else pb.GetScanStatusRequest(map=map, client_scan_id=scan_id))
        return self._call("GetScanStatus", req)

    def wait_integrated(self, map: str, seq: Optional[int] = None, scan_id: Optional[str] = None,
                        timeout_s: float = 60.0, poll_s: float = 0.02) -> "pb.ScanStatus":
        """Waits until a scan is integrated or failed; returns its ScanStatus.

        Without seq and scan_id, waits for the map's latest acknowledged scan (scans integrate
        in journal order, so then every scan acknowledged so far is done). Raises TimeoutError.
        """
        if seq is None and scan_id is None:
            seq = self.get_map(map).scans_acknowledged
            if seq == 0:
                raise ValueError(f"map '{map}' has no scans to wait for")
        deadline = time.monotonic() + timeout_s
        delay = poll_s
        while True:
            status = self.scan_status(map, seq=seq, scan_id=scan_id)
            if status.state in (pb.ScanStatus.STATE_INTEGRATED, pb.ScanStatus.STATE_FAILED):
                return status
            if time.monotonic() > deadline:
                raise TimeoutError(f"scan {seq if seq is not None else scan_id!r} of map '{map}' "
                                   f"is still queued after {timeout_s} s")
            time.sleep(delay)
            delay = min(delay * 1.5, 0.5)

    # ---- queries -------------------------------------------------------------------------

    def query_points(self, map: str, xyz: np.ndarray, depth: int = 16, top_labels: int = 3,
                     batch: int = 200_000) -> PointsResult:
        """The voxel state, occupancy and labels at each of the (N, 3) world points.

        ``depth`` 1..16 (16: finest voxels). Batches of ``batch`` points go in separate calls
        (the server takes at most 1,000,000 a call); ``integrated_seq`` is then the oldest map
        state any batch saw.
        """
        q = _points3(xyz, "xyz", np.float64)
        if not 1 <= depth <= 16:
            raise ValueError(f"depth must be 1..16 (got {depth})")
        if not 1 <= top_labels <= 32:
            raise ValueError(f"top_labels must be 1..32 (got {top_labels})")
        if not 1 <= batch <= MAX_QUERY_POINTS:
            raise ValueError(f"batch must be 1..{MAX_QUERY_POINTS} (got {batch})")
        parts = []
        for lo in range(0, max(len(q), 1), batch):
            part = q[lo:lo + batch]
            req = pb.QueryPointsRequest(map=map, depth=depth, top_labels=top_labels)
            req.MergeFromString(_wire.packed_double(2, part.reshape(-1)))
            try:
                raw = self._query_points_raw(req, timeout=self.timeout_s)
            except grpc.RpcError as e:
                raise from_rpc_error(e, "QueryPoints", self.request_id) from None
            parts.append(_points_result(raw, len(part)))
        if len(parts) == 1:
            return parts[0]
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])
        return PointsResult(state=cat("state"), occupancy=cat("occupancy"), argmax=cat("argmax"),
                            entropy=cat("entropy"), depth=cat("depth"),
                            label_ids=cat("label_ids"), label_probs=cat("label_probs"),
                            integrated_seq=min(p.integrated_seq for p in parts))

    def query_region(self, map: str, min_xyz, max_xyz, *, depth: int = 16,
                     exclude_free: bool = False, exclude_occupied: bool = False,
                     class_id: Optional[int] = None, min_class_prob: float = 0.0,
                     page_size: int = 0,
                     timeout_s: Optional[float] = None) -> Iterator[RegionPage]:
        """Yields the voxels of the box [min_xyz, max_xyz] page by page, all from one snapshot.

        ``page_size`` voxels a page (0: the server's 10,000; at most 100,000). Closing the
        generator early cancels the call.
        """
        if not 1 <= depth <= 16:
            raise ValueError(f"depth must be 1..16 (got {depth})")
        req = pb.QueryRegionRequest(map=map, min=_vec3(min_xyz, "min_xyz"),
                                    max=_vec3(max_xyz, "max_xyz"), depth=depth,
                                    exclude_free=exclude_free, exclude_occupied=exclude_occupied,
                                    min_class_prob=float(min_class_prob),
                                    page_size=int(page_size))
        if class_id is not None:
            req.class_id = int(class_id)
        call = self._query_region_raw(req, timeout=self.timeout_s if timeout_s is None
                                      else timeout_s)
        try:
            for raw in call:
                yield _region_page(raw)
        except grpc.RpcError as e:
            raise from_rpc_error(e, "QueryRegion", self.request_id) from None
        finally:
            call.cancel()  # no-op once the stream has finished

    def query_region_all(self, map: str, min_xyz, max_xyz, **kwargs) -> RegionPage:
        """query_region's pages concatenated into one RegionPage."""
        return RegionPage.concatenate(list(self.query_region(map, min_xyz, max_xyz, **kwargs)))

    # ---- export and change feed ----------------------------------------------------------

    def export(self, map: str, format: str, path: str, depth: int = 16,
               timeout_s: Optional[float] = None) -> List[str]:
        """Exports the map and writes the streamed files; returns their paths, main file first.

        ``format``: ``bt``, ``color_ot`` (ColorOcTree), ``ply``, ``pcd`` or ``smap`` (``ot`` and
        ``color-ot`` are deprecated spellings of ``color_ot``). ``path`` is the
        main file (``out/street.bt``); the other files of the export (one per tile beyond the
        first, the ``.origin.json`` sidecar of .bt/.ot) go beside it, named after it the way the
        server names them after the map (``out/street.bt.origin.json``). When ``path`` is an
        existing folder, the server's names are used inside it. Each file is written to
        ``<name>.part`` and renamed once complete; the sidecar (docs/formats.md), which the
        server sends last, names the local files.
        """
        if isinstance(format, str):
            key = format.lower().lstrip(".")
            now = _DEPRECATED_SPELLINGS["format"].get(key)
            if now is not None:
                warnings.warn(f"format={format!r} is deprecated, use {now!r}", DeprecationWarning,
                              stacklevel=2)
                key = now
            if key not in _EXPORT:
                raise ValueError(f"format must be one of {sorted(_EXPORT)} (got {format!r})")
            fmt, ext = _EXPORT[key]
        else:
            fmt = int(format)
            ext = next((e for f, e in _EXPORT.values() if f == fmt), "")
        if not 1 <= depth <= 16:
            raise ValueError(f"depth must be 1..16 (got {depth})")
        if os.path.isdir(path):
            folder, stem = path, None
        else:
            folder = os.path.dirname(path) or "."
            base = os.path.basename(path)
            stem = base[:-len(ext)] if ext and base.endswith(ext) else base
        call = self._stub.ExportMap(pb.ExportMapRequest(map=map, format=fmt, depth=depth),
                                    timeout=self.timeout_s if timeout_s is None else timeout_s)
        written: List[str] = []
        renamed = {}  # server file name -> local file name
        current = None  # (server name, local path, file object, next offset)
        try:
            for c in call:
                name = c.file_name
                if not name or name != os.path.basename(name) or name in (".", ".."):
                    raise SemmapError(grpc.StatusCode.DATA_LOSS,
                                      f"the server sent an unusable file name {name!r}",
                                      "ExportMap")
                if current is None or current[0] != name:
                    if current is not None:
                        raise SemmapError(grpc.StatusCode.DATA_LOSS,
                                          f"file {current[0]!r} ended without last_of_file",
                                          "ExportMap")
                    local = name if stem is None else (
                        stem + name[len(map):] if name.startswith(map + ".") else name)
                    local = os.path.join(folder, local)
                    current = [name, local, open(local + ".part", "wb"), 0]
                if c.offset != current[3]:
                    raise SemmapError(grpc.StatusCode.DATA_LOSS,
                                      f"file {name!r}: chunk at offset {c.offset}, expected "
                                      f"{current[3]}", "ExportMap")
                current[2].write(c.data)
                current[3] += len(c.data)
                if c.last_of_file:
                    current[2].close()
                    renamed[name] = os.path.basename(current[1])
                    if name.endswith(".origin.json") and any(k != v for k, v in renamed.items()):
                        _rename_in_sidecar(current[1] + ".part", renamed)
                    os.replace(current[1] + ".part", current[1])
                    written.append(current[1])
                    current = None
        except grpc.RpcError as e:
            raise from_rpc_error(e, "ExportMap", self.request_id) from None
        finally:
            call.cancel()
            if current is not None:
                current[2].close()
                os.remove(current[1] + ".part")
        if not written:
            raise SemmapError(grpc.StatusCode.DATA_LOSS, "the export sent no files", "ExportMap")
        return written

    # ---- classifier models ---------------------------------------------------------------

    def upload_model(self, name: str, model: Union[bytes, str, os.PathLike],
                     chunk_bytes: int = 1 << 20,
                     timeout_s: Optional[float] = None) -> "pb.ModelInfo":
        """Uploads a model file as ``semmap train`` writes it (its bytes, or its path); returns
        its ModelInfo. The server checks that it loads: a corrupt file is InvalidArgumentError,
        another format version a SemmapError with code FAILED_PRECONDITION, a name in use
        AlreadyExistsError (names are immutable)."""
        if isinstance(model, (bytes, bytearray, memoryview)):
            data = bytes(model)
        else:
            with open(model, "rb") as f:
                data = f.read()
        if chunk_bytes < 1:
            raise ValueError("chunk_bytes must be >= 1")

        def chunks():
            yield pb.UploadModelChunk(
                header=pb.UploadModelHeader(name=name, size_bytes=len(data)))
            for lo in range(0, len(data), chunk_bytes):
                yield pb.UploadModelChunk(data=data[lo:lo + chunk_bytes])

        try:
            return self._stub.UploadModel(
                chunks(), timeout=self.timeout_s if timeout_s is None else timeout_s)
        except grpc.RpcError as e:
            raise from_rpc_error(e, "UploadModel", self.request_id) from None

    def list_models(self) -> List["pb.ModelInfo"]:
        """Every model of the server: name, backend, schema (classes), size, creation time and
        the maps that use it."""
        return list(self._call("ListModels", pb.ListModelsRequest()).models)

    def get_model(self, name: str) -> "pb.ModelInfo":
        return self._call("GetModel", pb.GetModelRequest(name=name))

    def delete_model(self, name: str) -> None:
        """Deletes a model; FAILED_PRECONDITION (naming the maps) while a map uses it."""
        self._call("DeleteModel", pb.DeleteModelRequest(name=name))

    def classify_scan(self, model: str, points: np.ndarray, *, T_world_sensor=None,
                      intensity: Optional[np.ndarray] = None, rgb: Optional[np.ndarray] = None,
                      probabilities: bool = False, block_size: int = 65536,
                      timeout_s: Optional[float] = None) -> ClassifyResult:
        """Classifies the points of one scan with a model of the server; nothing is fused.

        ``points`` (N, 3) are in the world frame, or in the sensor frame with ``T_world_sensor``
        (the features use heights: give the frame the model was trained in). They travel as
        doubles, so the server classifies exactly these coordinates. Returns per point the class
        id and its probability, and with ``probabilities=True`` every class's probability.
        """
        xyz = _points3(points, "points", np.float64)
        n = xyz.shape[0]
        if n == 0:
            raise ValueError("points is empty")
        if not 1 <= block_size <= MAX_BLOCK_POINTS:
            raise ValueError(f"block_size must be 1..{MAX_BLOCK_POINTS} (got {block_size})")
        intensity, rgb = _per_point_extras(n, intensity, rgb)
        header = pb.ClassifyScanHeader(model=model, num_points=n,
                                       want_probabilities=probabilities)
        if T_world_sensor is not None:
            header.T_world_sensor.CopyFrom(_pose(T_world_sensor))

        def chunks():
            yield pb.ClassifyScanChunk(header=header)
            yield from _point_blocks(pb.ClassifyScanChunk, xyz, block_size, f64=True,
                                     kind=pb.LABEL_KIND_NONE, labels=None, intensity=intensity,
                                     rgb=rgb)

        ids, conf, probs = [], [], []
        schema, classes = None, 0
        try:
            for raw in self._classify_raw(chunks(),
                                          timeout=self.timeout_s if timeout_s is None
                                          else timeout_s):
                if schema is None:
                    schema = pb.ClassifyScanPage.FromString(raw).schema
                f = _wire.decode(raw, {2: "uint", 3: "<f4", 4: "<f4"}, (1, 5, 6, 8))
                if int(f[1]) != sum(len(a) for a in ids):
                    raise SemmapError(grpc.StatusCode.DATA_LOSS, "ClassifyScan pages out of "
                                      "order", "ClassifyScan")
                classes = int(f[5])
                ids.append(f[2])
                conf.append(f[3])
                probs.append(f[4])
        except grpc.RpcError as e:
            raise from_rpc_error(e, "ClassifyScan", self.request_id) from None
        labels = np.concatenate(ids) if ids else np.zeros(0, dtype=np.uint64)
        if len(labels) != n:
            raise SemmapError(grpc.StatusCode.DATA_LOSS,
                              f"ClassifyScan answered {len(labels)} points of {n}",
                              "ClassifyScan")
        labels = np.where(labels == NO_LABEL, -1, labels.astype(np.int64)).astype(np.int32)
        p = None
        if probabilities:
            p = np.concatenate(probs).astype(np.float32).reshape(n, classes)
        return ClassifyResult(labels=labels, confidence=np.concatenate(conf).astype(np.float32),
                              probabilities=p, schema=schema)

    def watch(self, map: str, after_seq: int = 0,
              timeout_s: Optional[float] = None) -> "MapWatch":
        """The map's change feed: a MapEvent per integrated (or failed) scan after
        ``after_seq`` (the most recent 1024 are replayed first), then as they happen.

        Iterate the returned MapWatch; it ends when ``cancel()`` is called (from any thread),
        when ``timeout_s`` passes, or when the server shuts down. Use it as a context manager to
        cancel on exit.
        """
        call = self._stub.WatchMap(pb.WatchMapRequest(map=map, after_seq=after_seq),
                                   timeout=timeout_s)
        return MapWatch(call)


class MapWatch:
    """An iterator over WatchMap's events; ``cancel()`` ends it (thread-safe)."""

    def __init__(self, call):
        self._call = call

    def __iter__(self) -> "MapWatch":
        return self

    def __next__(self) -> MapEvent:
        try:
            ev = next(self._call)
        except grpc.RpcError as e:
            if e.code() in (grpc.StatusCode.DEADLINE_EXCEEDED, grpc.StatusCode.CANCELLED):
                raise StopIteration from None
            raise from_rpc_error(e, "WatchMap") from None
        return MapEvent(seq=ev.seq, client_scan_id=ev.client_scan_id, state=ev.state,
                        changed_tiles=_array(ev.changed_tiles, np.int32).reshape(-1, 3),
                        tiles_unknown=ev.tiles_unknown)

    def cancel(self) -> None:
        self._call.cancel()

    def __enter__(self) -> "MapWatch":
        return self

    def __exit__(self, *exc) -> None:
        self.cancel()
