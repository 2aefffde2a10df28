// The server's answer to a full queue: RESOURCE_EXHAUSTED with the trailing metadata
// `retry-after-ms` (docs/api.md). The services that send it and the clients that read it share
// the key and the parsing here.
#pragma once

#include <string_view>

namespace semmap::server {

/// The trailing-metadata key of the retry hint; its value is whole milliseconds.
inline constexpr char kRetryAfterMsKey[] = "retry-after-ms";

/// The milliseconds of a `retry-after-ms` value, at most 600000 (ten minutes), or -1 when it
/// does not start with a non-negative whole number.
int ParseRetryAfterMs(std::string_view value);

/// The retry hint in a call's trailing metadata (grpc::ClientContext::
/// GetServerTrailingMetadata()), or -1 when it is absent or unreadable.
template <typename Metadata>
int RetryAfterMs(const Metadata& trailing) {
  const auto it = trailing.find(kRetryAfterMsKey);
  if (it == trailing.end()) return -1;
  return ParseRetryAfterMs(std::string_view(it->second.data(), it->second.size()));
}

}  // namespace semmap::server
