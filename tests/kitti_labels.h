// SemanticKITTI label files as SemanticKITTI ships them, made at test time from the shared
// frames, which carry train ids 0..18 instead (their PROVENANCE.md): nothing of the shared data
// is copied into the repository.
#pragma once

#include <cstdint>
#include <filesystem>
#include <fstream>
#include <string>
#include <vector>

namespace semmap::testing_util {

/// semantic-kitti.yaml's learning_map_inv: the original id of each train id (the yaml numbers
/// them 1..19; the shared files hold them minus 1).
inline constexpr uint32_t kKittiOriginalIdOfTrainId[19] = {10, 11, 15, 18, 20, 30, 31, 32, 40, 44,
                                                           48, 49, 50, 51, 70, 71, 72, 80, 81};

inline std::vector<uint32_t> ReadLabelFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::vector<uint32_t> v;
  uint32_t x = 0;
  while (in.read(reinterpret_cast<char*>(&x), sizeof x)) v.push_back(x);
  return v;
}

inline void WriteLabelFile(const std::string& path, const std::vector<uint32_t>& values) {
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(reinterpret_cast<const char*>(values.data()),
            static_cast<std::streamsize>(values.size() * sizeof(uint32_t)));
}

/// Writes `dir`/<stem>.label with the original SemanticKITTI ids of the train-id frame `bin`
/// (its .label beside it) and links `dir`/<stem>.bin to `bin`; returns that .bin path (the
/// readers find the .label beside it). As in SemanticKITTI's own files, some points carry the
/// other ids learning_map folds into the same class (every other car point a moving car, 252;
/// every fifth road point a lane marking, 60), and car points an instance id in the upper 16
/// bits. Every point keeps its class. Empty on failure.
inline std::string WriteOriginalIdFrame(const std::string& bin, const std::string& dir) {
  const std::filesystem::path src(bin);
  const std::vector<uint32_t> train =
      ReadLabelFile((src.parent_path() / (src.stem().string() + ".label")).string());
  if (train.empty()) return "";
  std::vector<uint32_t> original(train.size());
  for (size_t i = 0; i < train.size(); ++i) {
    const uint32_t t = train[i] & 0xFFFFu;
    if (t >= 19) return "";
    uint32_t id = kKittiOriginalIdOfTrainId[t];
    if (id == 10 && i % 2 == 1) id = 252;
    if (id == 40 && i % 5 == 0) id = 60;
    const uint32_t instance = id == 10 || id == 252 ? 1 + static_cast<uint32_t>(i % 7) : 0;
    original[i] = (instance << 16) | id;
  }
  const std::filesystem::path out_bin = std::filesystem::path(dir) / src.filename();
  std::error_code ec;
  std::filesystem::create_symlink(std::filesystem::absolute(src), out_bin, ec);
  if (ec) return "";
  WriteLabelFile((std::filesystem::path(dir) / (src.stem().string() + ".label")).string(),
                 original);
  return out_bin.string();
}

}  // namespace semmap::testing_util
