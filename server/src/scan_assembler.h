// ScanAssembler: the server's side of an IngestScan stream. It builds the Scan from the header
// and the point blocks under the server's limits (IngestLimits, from the flags): counts, sizes,
// label codes against the map's schema, the extent and the scan's cost. The pose goes through the
// public conversion (semmap/convert/convert.h: PoseFromProto); what is policy stays here.
#pragma once

#include <cstdint>
#include <optional>
#include <string>

#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::server {

namespace v1 = ::semmap::v1;

/// Limits of one IngestScan call.
struct IngestLimits {
  size_t max_points_per_block = 1 << 18;  // 262,144 points (3 MiB of float xyz)
  size_t max_points_per_scan = 4'000'000;
  size_t max_client_scan_id = 256;
  /// The cost one scan may have (EstimateScanCost): voxels its rays cross, bytes it may add.
  uint64_t max_scan_ray_voxels = 2'000'000'000;
  uint64_t max_scan_map_bytes = uint64_t{1} << 30;
};

/// Builds a Scan from an IngestScan stream: one header, then point blocks. Each call validates
/// what it is given against the map's options and the limits; points with NaN/Inf coordinates
/// are dropped and counted (with their labels). Not thread-safe (one per call).
class ScanAssembler {
 public:
  ScanAssembler(const MapOptions& options, const IngestLimits& limits)
      : options_(options), limits_(limits) {}

  /// The header must come first and only once.
  Status AddHeader(const v1::ScanHeader& header);
  Status AddBlock(const v1::PointBlock& block);
  /// Checks the whole scan (not empty, count as announced, raw label codes that mostly fit the
  /// map's schema, every point within the supported extent, its cost within the limits:
  /// OUT_OF_RANGE naming the limit otherwise) and hands it over, with Scan::unmapped_labels
  /// counted.
  StatusOr<Scan> Finish();

  bool has_header() const { return has_header_; }
  const std::string& map() const { return map_; }
  const std::string& client_scan_id() const { return client_scan_id_; }
  uint64_t points_received() const { return received_; }
  /// Bytes the scan being assembled holds per point (coordinates, labels, extras), for the byte
  /// budget of the call.
  uint64_t BytesPerPoint() const;

 private:
  Status CheckCost() const;
  /// Counts the raw codes the schema does not map into scan_.unmapped_labels; INVALID_ARGUMENT
  /// naming the schema that fits when most labelled points are unmapped (label_check.h).
  Status CheckLabelCodes();

  const MapOptions& options_;
  IngestLimits limits_;
  bool has_header_ = false;
  std::string map_, client_scan_id_;
  v1::LabelKind kind_ = v1::LABEL_KIND_NONE;
  uint64_t announced_ = 0;
  uint64_t received_ = 0;
  Scan scan_;
  bool no_raycast_ = false;  ///< header.no_raycast: the scan is journaled without its origin
  // Whether the blocks carry intensity / rgb: fixed by the first block, and every later block
  // must agree (the scan's arrays are per point, so a field carried by some blocks only would
  // leave them shorter than the points).
  std::optional<bool> has_intensity_, has_rgb_;
  uint64_t blocks_ = 0;  ///< blocks received
};

}  // namespace semmap::server
