#include "semmap/server/retry_after.h"

#include <algorithm>
#include <charconv>

namespace semmap::server {

int ParseRetryAfterMs(std::string_view value) {
  long ms = -1;
  const auto [end, error] = std::from_chars(value.data(), value.data() + value.size(), ms);
  if (error != std::errc() || end == value.data() || ms < 0) return -1;
  return static_cast<int>(std::min(ms, 600000L));
}

}  // namespace semmap::server
