// Internal: the PCL-backed PCD / PLY reader. Only readers_pcl.cpp includes PCL headers (they are
// slow to compile); readers.cpp calls through this header.
#pragma once

#include <string>

#include "semmap/mapstore/readers.h"
#include "semmap/mapstore/scan.h"
#include "semmap/mapstore/status.h"

namespace semmap::internal {

/// Reads a .pcd (`ply` false, with PCL after checking its header against the file's size) or .ply
/// (`ply` true, with semmap's own parser) file into a Scan: x y z (float32 or float64, kept at
/// full precision), `label`/`classification` (any integer type, or a float that
/// holds an integer) -> raw_labels, `rgb`/`rgba` (packed) or `red green blue` -> rgb,
/// `intensity`/`reflectance` -> intensity. Non-finite points are dropped and counted. The caller
/// has checked that the file exists. Thread-compatible.
StatusOr<Scan> ReadPclFile(const std::string& path, bool ply, const ReadOptions& options);

}  // namespace semmap::internal
