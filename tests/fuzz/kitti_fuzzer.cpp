// KITTI: the Velodyne `.bin` with its SemanticKITTI `.label` (beside it, or in the sibling
// labels/ folder of a sequence), and the text files of an odometry sequence, calib.txt and the
// poses file.
//
// Input: one mode byte, then FuzzedDataProvider's bytes. Mode % 5: 0 a .bin alone; 1 a .bin and
// a .label beside it; 2 the same in velodyne/ and labels/ folders; 3 calib.txt; 4 a poses file.
// For modes 1 and 2 the provider's last bytes give the length of the .label, taken from its
// front; the rest is the .bin.
#include <fuzzer/FuzzedDataProvider.h>

#include <cstddef>
#include <cstdint>
#include <string>

#include "reader_fuzz.h"

namespace {

using semmap::fuzz::Check;
using semmap::fuzz::ScratchDir;
using semmap::fuzz::WriteFile;

void ReadBin(const std::string& bin_path, const std::string& label_path, FuzzedDataProvider* in,
             bool with_label) {
  if (with_label) {
    const size_t n = in->ConsumeIntegralInRange<size_t>(0, in->remaining_bytes());
    WriteFile(label_path, in->ConsumeBytesAsString(n));
  } else {
    semmap::fuzz::RemoveFile(label_path);
  }
  WriteFile(bin_path, in->ConsumeRemainingBytesAsString());
  semmap::ReadOptions o;
  o.format = semmap::ScanFormat::kKittiBin;
  semmap::ReadStats stats;
  auto scan = semmap::ReadScan(bin_path, o, &stats);
  if (!scan.ok()) return;
  semmap::fuzz::CheckReadScan(*scan);
  Check(scan->intensity.size() == scan->points.size(), "a KITTI point without its reflectance");
  Check(with_label == !stats.label_path.empty(), "the .label file was not found or misnamed");
  Check(!with_label || scan->raw_labels.size() == scan->points.size(), "a point without a label");
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  if (size < 1) return -1;
  const int mode = data[0] % 5;
  FuzzedDataProvider in(data + 1, size - 1);
  const ScratchDir& dir = ScratchDir::Get();
  switch (mode) {
    case 0:
    case 1:
      ReadBin(dir.File("000000.bin"), dir.File("000000.label"), &in, mode == 1);
      break;
    case 2: {
      const std::string seq = dir.Folder("seq");
      dir.Folder("seq/velodyne");
      dir.Folder("seq/labels");
      ReadBin(seq + "/velodyne/000000.bin", seq + "/labels/000000.label", &in, true);
      break;
    }
    case 3: {
      const std::string path = dir.File("calib.txt");
      WriteFile(path, in.ConsumeRemainingBytesAsString());
      auto calib = semmap::ReadKittiCalib(path);
      (void)calib;
      break;
    }
    case 4: {
      const std::string path = dir.File("poses.txt");
      WriteFile(path, in.ConsumeRemainingBytesAsString());
      auto poses = semmap::ReadKittiPoses(path);
      if (poses.ok()) {
        for (const auto& P : *poses) Check(P.matrix().allFinite(), "a non-finite KITTI pose");
      }
      break;
    }
  }
  return 0;
}
