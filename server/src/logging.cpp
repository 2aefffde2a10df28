#include "logging.h"

#include <spdlog/pattern_formatter.h>
#include <nlohmann/json.hpp>

#include <chrono>
#include <cstdio>
#include <ctime>
#include <memory>

namespace semmap::server {

namespace {

// The call scopes of this thread, innermost last, and the fields of the event being logged:
// spdlog's default logger formats on the thread that logs, so the formatter reads them here.
thread_local std::vector<const LogFields*> t_scopes;
thread_local const LogFields* t_event = nullptr;

template <class F>
void ForEachField(F&& f) {
  for (const LogFields* scope : t_scopes) {
    for (const auto& kv : *scope) f(kv);
  }
  if (t_event != nullptr) {
    for (const auto& kv : *t_event) f(kv);
  }
}

std::string TextValue(const LogValue& v) {
  if (const auto* s = std::get_if<std::string>(&v)) {
    // Quoted when a space, quote or '=' would make the line ambiguous to split.
    if (!s->empty() && s->find_first_of(" \"=") == std::string::npos) return *s;
    std::string q = "\"";
    for (char c : *s) {
      if (c == '"' || c == '\\') q += '\\';
      q += c;
    }
    return q + "\"";
  }
  if (const auto* i = std::get_if<int64_t>(&v)) return std::to_string(*i);
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.6g", std::get<double>(v));
  return buf;
}

std::string Rfc3339Utc(std::chrono::system_clock::time_point t) {
  const auto ms =
      std::chrono::duration_cast<std::chrono::milliseconds>(t.time_since_epoch()).count();
  const std::time_t secs = static_cast<std::time_t>(ms / 1000);
  std::tm tm{};
  gmtime_r(&secs, &tm);
  char buf[80];  // room for any int the compiler cannot rule out
  std::snprintf(buf, sizeof buf, "%04d-%02d-%02dT%02d:%02d:%02d.%03dZ", tm.tm_year + 1900,
                tm.tm_mon + 1, tm.tm_mday, tm.tm_hour, tm.tm_min, tm.tm_sec,
                static_cast<int>(ms % 1000));
  return buf;
}

std::string_view LevelName(spdlog::level::level_enum level) {
  const auto sv = spdlog::level::to_string_view(level);
  return std::string_view(sv.data(), sv.size());
}

// spdlog's usual pattern with the fields appended to the message as key=value.
class TextFormatter final : public spdlog::formatter {
 public:
  TextFormatter() : inner_(std::make_unique<spdlog::pattern_formatter>()) {}
  void format(const spdlog::details::log_msg& msg, spdlog::memory_buf_t& dest) override {
    std::string text(msg.payload.data(), msg.payload.size());
    ForEachField([&](const auto& kv) { text += " " + kv.first + "=" + TextValue(kv.second); });
    spdlog::details::log_msg with_fields = msg;
    with_fields.payload = spdlog::string_view_t(text.data(), text.size());
    inner_->format(with_fields, dest);
  }
  std::unique_ptr<spdlog::formatter> clone() const override {
    return std::make_unique<TextFormatter>();
  }

 private:
  std::unique_ptr<spdlog::pattern_formatter> inner_;
};

class JsonFormatter final : public spdlog::formatter {
 public:
  void format(const spdlog::details::log_msg& msg, spdlog::memory_buf_t& dest) override {
    LogFields fields;
    ForEachField([&](const auto& kv) { fields.push_back(kv); });
    const std::string line =
        JsonLogLine(Rfc3339Utc(msg.time), LevelName(msg.level),
                    std::string_view(msg.payload.data(), msg.payload.size()), fields) +
        "\n";
    dest.append(line.data(), line.data() + line.size());
  }
  std::unique_ptr<spdlog::formatter> clone() const override {
    return std::make_unique<JsonFormatter>();
  }
};

}  // namespace

std::string JsonLogLine(std::string_view ts, std::string_view level, std::string_view msg,
                        const LogFields& fields) {
  nlohmann::ordered_json j;
  j["ts"] = ts;
  j["level"] = level;
  j["msg"] = msg;
  for (const auto& [key, value] : fields) {
    // A key given twice (a call's map, then the event's) keeps the later, more specific value.
    std::visit([&, k = key](const auto& v) { j[k] = v; }, value);
  }
  return j.dump(-1, ' ', false, nlohmann::ordered_json::error_handler_t::replace);
}

void SetLogFormat(LogFormat format) {
  if (format == LogFormat::kJson) {
    spdlog::set_formatter(std::make_unique<JsonFormatter>());
  } else {
    spdlog::set_formatter(std::make_unique<TextFormatter>());
  }
}

void LogEvent(spdlog::level::level_enum level, std::string_view msg, const LogFields& fields) {
  const LogFields* outer = t_event;
  t_event = &fields;
  spdlog::log(level, "{}", msg);
  t_event = outer;
}

ScopedLogFields::ScopedLogFields(const LogFields* fields) : fields_(fields) {
  t_scopes.push_back(fields_);
}

ScopedLogFields::~ScopedLogFields() {
  if (!t_scopes.empty() && t_scopes.back() == fields_) t_scopes.pop_back();
}

}  // namespace semmap::server
