// 3DTK / slam6D `.3d` scans with their `.frames` or `.pose` file.
//
// Input: one flags byte, then FuzzedDataProvider's bytes. Flags bit 0: write a .frames file;
// bit 1: write a .pose file; bit 2: ReadOptions::use_3dtk_frames; bit 3: drop_3dtk_max_range.
// The companions come first (each a length-limited string), the rest is the scan.
#include <fuzzer/FuzzedDataProvider.h>

#include <cstddef>
#include <cstdint>
#include <string>

#include "reader_fuzz.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  const uint8_t flags = data[0];
  FuzzedDataProvider in(data + 1, size - 1);
  const semmap::fuzz::ScratchDir& dir = semmap::fuzz::ScratchDir::Get();
  const std::string frames = dir.File("scan000.frames");
  const std::string pose = dir.File("scan000.pose");
  if (flags & 1) {
    semmap::fuzz::WriteFile(frames, in.ConsumeRandomLengthString(4096));
  } else {
    semmap::fuzz::RemoveFile(frames);
  }
  if (flags & 2) {
    semmap::fuzz::WriteFile(pose, in.ConsumeRandomLengthString(1024));
  } else {
    semmap::fuzz::RemoveFile(pose);
  }
  semmap::ReadOptions o;
  o.use_3dtk_frames = (flags & 4) != 0;
  o.drop_3dtk_max_range = (flags & 8) != 0;
  semmap::fuzz::ReadAndCheck("scan000.3d", in.ConsumeRemainingBytesAsString(),
                             semmap::ScanFormat::k3dtk, o);
  return 0;
}
