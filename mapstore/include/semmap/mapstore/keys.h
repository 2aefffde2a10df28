// Integer voxel keys and tile keys, kept apart from metric points (STYLE: separate types,
// explicit conversions).
//
// The map's grid is cut into super-tiles of 2^16 voxels per axis, each the key space of one
// OctoMap octree of depth 16. Global voxel index g along an axis is floor(x / resolution);
// super-tile s and local OctoMap key k satisfy g + 32768 = s * 65536 + k, so super-tile (0, 0, 0)
// is exactly OctoMap's own key space (k = g + 32768) and coordinates beyond +-2^15 * resolution
// land in other super-tiles.
//
// A map stores, loads and checkpoints its data in tiles: cubes of 2^tile_depth voxels per axis
// (MapOptions::tile_depth), tile t = floor((g + 32768) / 2^tile_depth) per axis. With
// tile_depth 16 a tile is a super-tile (the layout of maps written before tile_depth existed).
// A tile's key is also the index of its cube's node at octree depth 16 - tile_depth, so the
// node at depth d of the map's octree has index floor((g + 32768) / 2^(16 - d)): "node
// indices" below.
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
/// The smallest and largest tile_depth (docs/map.md, "Tiles"): a tile holds whole 8x8x8 blocks
/// of the batched update and stays large against its fixed cost (its record, its pools).
inline constexpr int kMinTileDepth = 4;
inline constexpr int kMaxTileDepth = kTreeDepth;
/// Global voxel indices are bounded so that every derived quantity fits comfortably in 64 bits
/// and in int32 tile coordinates; a point beyond +-kMaxGlobalIndex voxels is OUT_OF_RANGE.
inline constexpr int64_t kMaxGlobalIndex = int64_t{1} << 30;

/// A voxel at the finest resolution, in global integer coordinates.
struct GlobalKey {
  int64_t x = 0, y = 0, z = 0;
  bool operator==(const GlobalKey& o) const { return x == o.x && y == o.y && z == o.z; }
  bool operator!=(const GlobalKey& o) const { return !(*this == o); }
};

/// Integer coordinates of a tile, a super-tile or a node index (see above).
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

/// A local OctoMap key (each component in [0, 65536)) inside a super-tile.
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

/// The super-tile holding voxel `g` (the tile of tile_depth 16).
inline TileKey TileOf(const GlobalKey& g) {
  return TileKey{static_cast<int32_t>(FloorDiv(g.x + kTileKeyOffset, kTileVoxels)),
                 static_cast<int32_t>(FloorDiv(g.y + kTileKeyOffset, kTileVoxels)),
                 static_cast<int32_t>(FloorDiv(g.z + kTileKeyOffset, kTileVoxels))};
}

/// The OctoMap key of voxel `g` in super-tile `t`, and back.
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

/// The index of the node at octree depth `depth` (0..16) containing voxel `g` (depth 0: its
/// super-tile; depth 16 - tile_depth: its tile).
inline TileKey NodeIndexOf(const GlobalKey& g, int depth) {
  const int shift = kTreeDepth - depth;
  return TileKey{static_cast<int32_t>((g.x + kTileKeyOffset) >> shift),
                 static_cast<int32_t>((g.y + kTileKeyOffset) >> shift),
                 static_cast<int32_t>((g.z + kTileKeyOffset) >> shift)};
}
/// The tile of `tile_depth` holding voxel `g`.
inline TileKey TileOf(const GlobalKey& g, int tile_depth) {
  return NodeIndexOf(g, kTreeDepth - tile_depth);
}
/// The super-tile holding the tile `t` of `tile_depth`.
inline TileKey SuperTileOf(const TileKey& t, int tile_depth) {
  const int shift = kTreeDepth - tile_depth;
  return TileKey{t.x >> shift, t.y >> shift, t.z >> shift};
}
/// The first voxel of the node with index `n` at octree depth `depth`.
inline GlobalKey NodeMinCorner(const TileKey& n, int depth) {
  const int shift = kTreeDepth - depth;
  return GlobalKey{(int64_t{n.x} << shift) - kTileKeyOffset,
                   (int64_t{n.y} << shift) - kTileKeyOffset,
                   (int64_t{n.z} << shift) - kTileKeyOffset};
}

/// The world coordinates of a super-tile's OctoMap origin: an octree exported from super-tile t
/// has world = tile_origin + octomap coordinates.
inline Eigen::Vector3d TileOrigin(const TileKey& t, double resolution_m) {
  return Eigen::Vector3d(t.x, t.y, t.z) * (static_cast<double>(kTileVoxels) * resolution_m);
}

}  // namespace semmap
