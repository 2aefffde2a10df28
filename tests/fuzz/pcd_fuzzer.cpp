// PCD files through ReadScan (PCL's reader behind semmap's header check, readers_pcl.cpp).
// Input: one flags byte (bit 0: read labels, bit 1: the VIEWPOINT as the pose), then the file.
#include <cstddef>
#include <cstdint>

#include "reader_fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  semmap::ReadOptions o;
  o.read_labels = (data[0] & 1) != 0;
  o.pcd_viewpoint_as_pose = (data[0] & 2) != 0;
  semmap::fuzz::ReadAndCheck("in.pcd",
                             std::string_view(reinterpret_cast<const char*>(data) + 1, size - 1),
                             semmap::ScanFormat::kPcd, o);
  return 0;
}
