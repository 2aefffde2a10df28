// Conversions between the public API's protobuf messages and semmap's domain types (poses, map
// options and config, label schemas, voxel states, store usage), with the validation that makes
// bad input a precise status naming the field before anything is stored. Shared by the server,
// the CLI and the tests; the server's own policy (its limits, admission, the handlers) stays in
// server/src and calls these. The planning requests are in plan.h and traversable.h, the scan
// encoder in scan.h, the request fields of declared parameters in param_fields.h.
#pragma once

#include <cstdint>
#include <string>

#include "semmap/mapstore/map_options.h"
#include "semmap/mapstore/semantic_map.h"
#include "semmap/mapstore/status.h"
#include "semmap/mapstore/store.h"
#include "semmap/v1/map_service.pb.h"

namespace semmap::convert {

namespace v1 = ::semmap::v1;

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
/// A rigid transform -> Pose as its row-major 3x4 `matrix`: the form the clients send, because
/// the server applies it exactly (a quaternion would be rebuilt and normalized there, which moves
/// a few points of a KITTI scan into the neighbouring voxel).
void PoseToProto(const Eigen::Isometry3d& T, v1::Pose* out);

/// MapConfig -> MapOptions (the schema by built-in name, or inline JSON; the other fields by
/// MapOptionsParams, unset ones the defaults). Errors name the field and the limit
/// ("config.top_k must be in [2, 8] (got 9)"); resolution_m is required.
StatusOr<MapOptions> MapOptionsFromProto(const v1::MapConfig& config);
void MapOptionsToProto(const MapOptions& options, v1::MapConfig* config);
void SchemaToProto(const LabelSchema& schema, v1::LabelSchema* out);

/// The domain Status of a LabelSchema's JSON/built-in name given in a MapConfig.
StatusOr<LabelSchema> SchemaFromConfigString(const std::string& text);

v1::VoxelState VoxelStateToProto(VoxelState s);

/// A map's part of the store (MapInfo.store): its sizes and the range of sequence numbers whose
/// raw scans the journal holds, from the store's view of the map.
void MapStoreUsageToProto(const StoredMapInfo& info, v1::StoreUsage* out);
/// The whole store (ListMapsResponse.store) and the retention policy.
void StoreUsageToProto(const StoreUsage& usage, uint64_t retention_bytes, double retention_age_s,
                       v1::StoreUsage* out);

}  // namespace semmap::convert
