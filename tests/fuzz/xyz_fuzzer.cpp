// Plain `x y z [label]` text through ReadScan.
// Input: one flags byte (bit 0: read labels), then the file.
#include <cstddef>
#include <cstdint>

#include "reader_fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  semmap::ReadOptions o;
  o.read_labels = (data[0] & 1) != 0;
  semmap::fuzz::ReadAndCheck("in.xyz",
                             std::string_view(reinterpret_cast<const char*>(data) + 1, size - 1),
                             semmap::ScanFormat::kXyzText, o);
  return 0;
}
