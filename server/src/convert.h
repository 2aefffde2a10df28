// Conversions between the public API's protobuf messages and semmap's domain types, with the
// validation that makes bad input a precise status before anything is stored. The only place
// besides the service handlers where protobuf types appear.
#pragma once

#include <cstdint>
#include <optional>
#include <string>

#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"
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

/// The longest name CreateMap accepts (the proto's contract). The store allows longer names
/// (kMaxMapNameLength) for its other objects, and maps stored under longer names stay readable.
inline constexpr size_t kMaxNewMapNameLength = 64;
/// ValidateMapName, and at most kMaxNewMapNameLength characters.
Status ValidateNewMapName(const std::string& name);

/// A size field of a request (page sizes, label counts) as the unsigned value it is: `value`, or
/// `fallback` when it is 0. INVALID_ARGUMENT naming `field` and the limit when it exceeds `max`.
StatusOr<uint32_t> SizeField(uint64_t value, uint32_t fallback, uint32_t max, const char* field);

/// How far the rotation part R of a Pose's `matrix` may be from a rotation: every entry of
/// R^T R - I, and det(R) - 1, within this. KITTI's pose files are within 1e-6 (seq 00: 2.2e-7,
/// the velodyne poses composed with the calibration 6.6e-7); at 100 m from the sensor 1e-5 moves
/// a point by at most a millimetre.
inline constexpr double kPoseRotationTolerance = 1e-5;

/// A Pose -> the rigid transform it carries, validated: the matrix form exactly as sent, else the
/// normalized quaternion and the translation (proto/semmap/v1/map_service.proto). `field` names
/// the pose in messages ("header.T_world_sensor"); the translation must lie within +-`bound_m`
/// per axis (OUT_OF_RANGE), everything else is INVALID_ARGUMENT naming the field and the limit.
StatusOr<Eigen::Isometry3d> PoseFromProto(const v1::Pose& pose, const std::string& field,
                                          double bound_m);

/// MapConfig -> MapOptions (the schema by built-in name, or inline JSON; the other fields by
/// MapOptionsParams, unset ones the defaults). Errors name the field and the limit
/// ("config.top_k must be in [2, 8] (got 9)"); resolution_m is required.
StatusOr<MapOptions> MapOptionsFromProto(const v1::MapConfig& config);
void MapOptionsToProto(const MapOptions& options, v1::MapConfig* config);
void SchemaToProto(const LabelSchema& schema, v1::LabelSchema* out);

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

/// The domain Status of a LabelSchema's JSON/built-in name given in a MapConfig.
StatusOr<LabelSchema> SchemaFromConfigString(const std::string& text);

v1::VoxelState VoxelStateToProto(VoxelState s);

/// A map's part of the store (MapInfo.store): its sizes and the range of sequence numbers whose
/// raw scans the journal holds, from the store's view of the map.
void MapStoreUsageToProto(const StoredMapInfo& info, v1::StoreUsage* out);
/// The whole store (ListMapsResponse.store) and the retention policy.
void StoreUsageToProto(const StoreUsage& usage, uint64_t retention_bytes, double retention_age_s,
                       v1::StoreUsage* out);

}  // namespace semmap::server
