// semmapd's log lines: one line per event, as text or as one JSON object a line
// (docs/server.md, "Logs and request ids"). The server logs through spdlog's default logger as
// before; the formatter installed here adds the fields of the event (LogEvent) and of the call
// the logging thread is serving (ScopedLogFields: the request id and the map), so that every
// line a handler writes names its call.
#pragma once

#include <spdlog/spdlog.h>

#include <cstdint>
#include <string>
#include <string_view>
#include <utility>
#include <variant>
#include <vector>

#include "semmap/server/server.h"

namespace semmap::server {

/// A field's value: text, an integer or a number (JSON keeps the type).
using LogValue = std::variant<std::string, int64_t, double>;
using LogFields = std::vector<std::pair<std::string, LogValue>>;

/// Makes every sink of spdlog's default logger write `format` from now on. Process-wide (the
/// logger is); Server::Start calls it with its option, so the last server started decides.
void SetLogFormat(LogFormat format);

/// Logs `msg` with `fields` after the fields of the calling thread's scope.
void LogEvent(spdlog::level::level_enum level, std::string_view msg, const LogFields& fields);

/// While it lives, every line logged on this thread carries `fields` (after any outer scope's).
/// `fields` is read at each line, so the owner may add to it while the scope lives (a handler
/// that learns its map); it must outlive the scope. Scopes nest and must be destroyed in reverse
/// order on the thread that made them.
class ScopedLogFields {
 public:
  explicit ScopedLogFields(const LogFields* fields);
  ~ScopedLogFields();
  ScopedLogFields(const ScopedLogFields&) = delete;
  ScopedLogFields& operator=(const ScopedLogFields&) = delete;

 private:
  const LogFields* fields_;
};

/// `line` rendered as one JSON object: {"ts":..., "level":..., "msg":..., fields...}. `ts` is
/// UTC with milliseconds (RFC 3339). Invalid UTF-8 in text is replaced, never dropped.
std::string JsonLogLine(std::string_view ts, std::string_view level, std::string_view msg,
                        const LogFields& fields);

}  // namespace semmap::server
