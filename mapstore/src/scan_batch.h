// Internal: turns one registered scan into per-tile, Morton-sorted voxel updates in 8x8x8 blocks
// of bit masks (OctoMap's insertPointCloud semantics: every voxel a ray passes is updated once as
// free, every endpoint voxel once as occupied, occupied wins) plus one label observation per
// labelled endpoint voxel. Independent of the payload layout.
#pragma once

#include <memory>
#include <mutex>
#include <vector>

#include "label_codec.h"
#include "semantic_octree.h"
#include "semmap/mapstore/semantic_map.h"

namespace semmap::internal {

struct TileBatch {
  TileKey tile;               // of the map's tile_depth
  size_t begin = 0, end = 0;  // its blocks in ScanBatch::blocks
};

struct ScanBatch {
  std::vector<TileBatch> tiles;     // by super-tile in ascending TileKey, inside by Morton code
  std::vector<BlockUpdate> blocks;  // per tile, ascending Morton code (in its super-tile)
  std::vector<float> observations;  // rows of num_classes, indexed by BlockUpdate::obs
};

/// Longest ray cast, in voxels; a longer ray is cut there like a max-range ray.
inline constexpr double kMaxRayVoxels = 1 << 18;

/// Bytes allocated by a vector.
template <class T>
size_t CapacityBytes(const std::vector<T>& v) {
  return v.capacity() * sizeof(T);
}

/// Working memory of one Integrate call: BuildScanBatch's buffers and the batch. A LIDAR scan
/// needs tens of MB of it, and fresh memory costs a page fault per 4 KiB, so it is leased from a
/// process-wide pool instead of allocated per call (or kept per map): integrations, of any map on
/// any thread, reuse warm memory, and only as many sets exist as integrations ran at once. The
/// pool keeps at most kIdle idle sets of at most kKeepBytes each.
class ScanScratch {
 public:
  static constexpr size_t kKeepBytes = size_t{64} << 20;
  static constexpr size_t kIdle = 2;

  /// Holds a set from the pool (or a new one) for its lifetime. A lease is used by one thread.
  class Lease {
   public:
    Lease();
    ~Lease();
    Lease(const Lease&) = delete;
    Lease& operator=(const Lease&) = delete;
    ScanScratch* operator->() const { return scratch_.get(); }
    ScanScratch* get() const { return scratch_.get(); }

   private:
    std::unique_ptr<ScanScratch> scratch_;
  };

  ScanScratch();
  ~ScanScratch();
  ScanScratch(const ScanScratch&) = delete;
  ScanScratch& operator=(const ScanScratch&) = delete;

  struct Buffers;  // defined in scan_batch.cpp
  Buffers& buffers() { return *buffers_; }
  ScanBatch& batch() { return batch_; }

 private:
  size_t CapacityBytes() const;

  std::unique_ptr<Buffers> buffers_;
  ScanBatch batch_;
};

/// Validates `scan` against the map options and builds its batch in scratch->batch() (reusing
/// its memory). Nothing is built on error.
Status BuildScanBatch(const MapOptions& options, const LabelCodec& codec, const Scan& scan,
                      const IntegrateOptions& opts, ScanScratch* scratch, IntegrationStats* stats);

}  // namespace semmap::internal
