// The encoder of a Scan into the wire's ScanHeader and PointBlocks (IngestScan, and the points of
// ClassifyScan), which the C++ client and the tests share so that a scan travels the same way
// from both. The server's side, which reads blocks back under its limits, is its ScanAssembler.
#pragma once

#include <cstddef>
#include <functional>

#include "semmap/mapstore/scan.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::convert {

namespace v1 = ::semmap::v1;

/// The labels `scan` carries as the wire names them: class ids, else class probabilities, else
/// raw label codes, else none.
v1::LabelKind LabelKindOf(const Scan& scan);

/// Whether every coordinate of `scan` is exactly a float (a LIDAR's float32 readings), so that
/// the points can travel as float `xyz` without loss.
bool PointsFitFloat(const Scan& scan);

/// How a scan's points travel in PointBlocks.
struct PointEncoding {
  /// The labels each block carries (none, class ids, probabilities or raw codes).
  v1::LabelKind labels = v1::LABEL_KIND_NONE;
  /// Coordinates as float `xyz` (exact only when PointsFitFloat) instead of double `xyz_f64`.
  bool float_xyz = false;
  /// Per-point intensity and colour, each sent when the scan has it for every point.
  bool intensity = true;
  bool rgb = true;
  /// Points per block; 0 counts as 1.
  size_t block_points = 65536;
};

/// The encoding of an upload (IngestScan): the scan's own labels (LabelKindOf), floats when that
/// loses nothing, else doubles (computed or UTM-sized coordinates), so that the server integrates
/// exactly the points read; intensity and colour when present.
PointEncoding UploadEncoding(const Scan& scan, size_t block_points);

/// The scan's own fields of a ScanHeader: T_world_sensor (PoseToProto) or else sensor_origin
/// when the scan has one, timestamp_s, and `labels` as the label kind. The call's fields (map,
/// client_scan_id, no_raycast) and num_points (announcing the count lets the server reserve the
/// scan's bytes at once) are the caller's to set.
void ScanHeaderToProto(const Scan& scan, v1::LabelKind labels, v1::ScanHeader* out);

/// Points [begin, end) of `scan` as one block, as `encoding` says (its block_points unused).
/// `out` is expected empty. Requires begin <= end <= scan.size() and the labels `encoding` names
/// present in the scan.
void PointBlockToProto(const Scan& scan, size_t begin, size_t end, const PointEncoding& encoding,
                       v1::PointBlock* out);

/// The scan's points as consecutive blocks of encoding.block_points, each handed to `write` in
/// order (to be moved into a chunk and sent); `write` returns false to stop (the stream closed).
/// Returns false when a write did, true when every block was written (none for an empty scan).
bool EncodePointBlocks(const Scan& scan, const PointEncoding& encoding,
                       const std::function<bool(v1::PointBlock&&)>& write);

}  // namespace semmap::convert
