// Shared-data lookup for tests: the real datasets live outside the repository (../shared/data
// beside the checkout, or $SEMMAP_DATA_DIR), and tests that need them skip when they are absent.
#pragma once

#include <cstdlib>
#include <filesystem>
#include <string>

#include <gtest/gtest.h>

namespace semmap::testing_util {

/// The folder the tests look in: $SEMMAP_DATA_DIR if set and non-empty, else
/// SEMMAP_SOURCE_DIR/../shared/data (SEMMAP_SOURCE_DIR is a compile definition of the test
/// binaries). It may not exist.
inline std::string DataDirCandidate() {
  const char* env = std::getenv("SEMMAP_DATA_DIR");
  if (env != nullptr && *env != '\0') return env;
#ifdef SEMMAP_SOURCE_DIR
  return std::string(SEMMAP_SOURCE_DIR) + "/../shared/data";
#else
  return "";
#endif
}

/// The shared data folder, or "" when it is absent.
inline std::string DataDir() {
  const std::string dir = DataDirCandidate();
  std::error_code ec;
  if (dir.empty() || !std::filesystem::is_directory(dir, ec)) return "";
  return dir;
}

/// `rel` inside the data folder ("kitti-seq00-poses-calib/calib_seq00_from_Aethernox.txt"), or ""
/// when the folder or that path is absent.
inline std::string DataPath(const std::string& rel) {
  const std::string dir = DataDir();
  if (dir.empty()) return "";
  const std::string path = dir + "/" + rel;
  std::error_code ec;
  return std::filesystem::exists(path, ec) ? path : "";
}

/// The seven Oakland 3-D part3 files (paths inside the data folder), which the real-data
/// planning and traversability tests map together.
inline constexpr const char* kOaklandPart3Files[] = {
    "oakland3d/oakland_part3_aj.xyz_label_conf", "oakland3d/oakland_part3_ak.xyz_label_conf",
    "oakland3d/oakland_part3_al.xyz_label_conf", "oakland3d/oakland_part3_am.xyz_label_conf",
    "oakland3d/oakland_part3_an.xyz_label_conf", "oakland3d/oakland_part3_ao.xyz_label_conf",
    "oakland3d/oakland_part3_ap.xyz_label_conf",
};

}  // namespace semmap::testing_util

/// Skips the current test (from its body) unless `rel` exists inside the shared data folder.
#define SEMMAP_REQUIRE_DATA(rel)                                                          \
  do {                                                                                    \
    if (::semmap::testing_util::DataPath(rel).empty()) {                                  \
      GTEST_SKIP() << "shared data not found: "                                           \
                   << ::semmap::testing_util::DataDirCandidate() + "/" + std::string(rel) \
                   << " (set SEMMAP_DATA_DIR)";                                           \
    }                                                                                     \
  } while (0)
