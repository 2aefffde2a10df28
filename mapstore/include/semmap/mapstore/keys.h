// Integer voxel keys and tile keys, kept apart from metric points (STYLE: separate types,
// explicit conversions).
//
// A map is a set of tiles. Each tile is one OctoMap-compatible octree of depth 16, so it spans
// 2^16 voxels per axis. Global voxel index g along an axis is floor(x / resolution); tile t and
// local OctoMap key k satisfy g + 32768 = t * 65536 + k, so tile (0, 0, 0) is exactly OctoMap's
// own key space (k = g + 32768) and coordinates beyond +-2^15 * resolution land in other tiles.
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <functional>

#include <Eigen/Core>

namespace semmap {

inline constexpr int kTreeDepth = 16;                             // OctoMap's depth
inline constexpr int64_t kTileVoxels = int64_t{1} << kTreeDepth;  // voxels per tile and axis
inline constexpr int64_t kTileKeyOffset = kTileVoxels / 2;        // OctoMap's tree_max_val
/// Global voxel indices are bounded so that every derived quantity fits comfortably in 64 bits
/// and in int32 tile coordinates; a point beyond +-kMaxGlobalIndex voxels is OUT_OF_RANGE.
inline constexpr int64_t kMaxGlobalIndex = int64_t{1} << 30;

/// A voxel at the finest resolution, in global integer coordinates.
struct GlobalKey {
  int64_t x = 0, y = 0, z = 0;
  bool operator==(const GlobalKey& o) const { return x == o.x && y == o.y && z == o.z; }
  bool operator!=(const GlobalKey& o) const { return !(*this == o); }
};

/// Integer coordinates of a tile.
struct TileKey {
  int32_t x = 0, y = 0, z = 0;
  bool operator==(const TileKey& o) const { return x == o.x && y == o.y && z == o.z; }
  bool operator!=(const TileKey& o) const { return !(*this == o); }
  bool operator<(const TileKey& o) const {
    if (x != o.x) return x < o.x;
    if (y != o.y) return y < o.y;
    return z < o.z;
  }
};

struct TileKeyHash {
  size_t operator()(const TileKey& k) const {
    uint64_t h = static_cast<uint32_t>(k.x) * 0x9E3779B97F4A7C15ull;
    h ^= static_cast<uint32_t>(k.y) * 0xC2B2AE3D27D4EB4Full + (h << 6) + (h >> 2);
    h ^= static_cast<uint32_t>(k.z) * 0x165667B19E3779F9ull + (h << 6) + (h >> 2);
    return static_cast<size_t>(h);
  }
};

/// A local OctoMap key (each component in [0, 65536)) inside a tile.
struct LocalKey {
  uint16_t x = 0, y = 0, z = 0;
  bool operator==(const LocalKey& o) const { return x == o.x && y == o.y && z == o.z; }
};

inline int64_t FloorDiv(int64_t a, int64_t b) {
  int64_t q = a / b;
  return (a % b != 0 && ((a < 0) != (b < 0))) ? q - 1 : q;
}

inline int64_t CoordToIndex(double coordinate_m, double inv_resolution) {
  // Same expression as OctoMap's coordToKey: floor(resolution_factor * coordinate).
  return static_cast<int64_t>(std::floor(inv_resolution * coordinate_m));
}

/// The centre of voxel index g along one axis (OctoMap's keyToCoord for tile 0).
inline double IndexToCoord(int64_t g, double resolution_m) {
  return (static_cast<double>(g) + 0.5) * resolution_m;
}

inline TileKey TileOf(const GlobalKey& g) {
  return TileKey{static_cast<int32_t>(FloorDiv(g.x + kTileKeyOffset, kTileVoxels)),
                 static_cast<int32_t>(FloorDiv(g.y + kTileKeyOffset, kTileVoxels)),
                 static_cast<int32_t>(FloorDiv(g.z + kTileKeyOffset, kTileVoxels))};
}

inline LocalKey LocalOf(const GlobalKey& g, const TileKey& t) {
  return LocalKey{static_cast<uint16_t>(g.x + kTileKeyOffset - int64_t{t.x} * kTileVoxels),
                  static_cast<uint16_t>(g.y + kTileKeyOffset - int64_t{t.y} * kTileVoxels),
                  static_cast<uint16_t>(g.z + kTileKeyOffset - int64_t{t.z} * kTileVoxels)};
}

inline GlobalKey GlobalOf(const TileKey& t, const LocalKey& k) {
  return GlobalKey{int64_t{t.x} * kTileVoxels + k.x - kTileKeyOffset,
                   int64_t{t.y} * kTileVoxels + k.y - kTileKeyOffset,
                   int64_t{t.z} * kTileVoxels + k.z - kTileKeyOffset};
}

/// The world coordinates of a tile's OctoMap origin: an octree exported from tile t has
/// world = tile_origin + octomap coordinates.
inline Eigen::Vector3d TileOrigin(const TileKey& t, double resolution_m) {
  return Eigen::Vector3d(t.x, t.y, t.z) * (static_cast<double>(kTileVoxels) * resolution_m);
}

}  // namespace semmap
