// Command-line parsing shared by the benchmark programs.
#pragma once

#include <sstream>
#include <string>
#include <vector>

namespace semmap::bench {

/// The non-empty items of a comma-separated list ("a,,b" -> {"a", "b"}).
inline std::vector<std::string> SplitCommas(const std::string& s) {
  std::vector<std::string> out;
  std::stringstream in(s);
  std::string item;
  while (std::getline(in, item, ','))
    if (!item.empty()) out.push_back(item);
  return out;
}

}  // namespace semmap::bench
