// What the reader targets share: reading one input through ReadScan and checking the promises of
// readers.h on whatever it returns.
#pragma once

#include <string>

#include "fuzz_util.h"
#include "semmap/mapstore/readers.h"

namespace semmap::fuzz {

/// The promises of readers.h about a scan a reader returned: no point with a NaN/Inf
/// coordinate, one label / intensity / 3 colour bytes per point when there are any, the source
/// set, and a finite pose when there is one.
inline void CheckReadScan(const Scan& scan) {
  const size_t n = scan.points.size();
  for (const Eigen::Vector3d& p : scan.points) Check(p.allFinite(), "a reader returned NaN/Inf");
  Check(scan.raw_labels.empty() || scan.raw_labels.size() == n, "raw_labels per point");
  Check(scan.labels.empty() || scan.labels.size() == n, "labels per point");
  Check(scan.intensity.empty() || scan.intensity.size() == n, "intensity per point");
  Check(scan.rgb.empty() || scan.rgb.size() == 3 * n, "rgb per point");
  Check(!scan.source.empty(), "a reader left Scan::source empty");
  if (scan.T_world_sensor) {
    Check(scan.T_world_sensor->matrix().allFinite(), "a reader returned a non-finite pose");
  }
}

/// Writes `bytes` to the scratch file `name` and reads it as `format`; checks the result when
/// the read succeeds.
inline void ReadAndCheck(const std::string& name, std::string_view bytes, ScanFormat format,
                         const ReadOptions& base = {}) {
  const std::string path = ScratchDir::Get().File(name);
  WriteFile(path, bytes);
  ReadOptions o = base;
  o.format = format;
  auto scan = ReadScan(path, o);
  if (scan.ok()) CheckReadScan(*scan);
}

}  // namespace semmap::fuzz
