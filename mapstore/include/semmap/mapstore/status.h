// Status and StatusOr: how recoverable errors travel through semmap's libraries.
//
// A small code set after LevelDB's Status; the codes are chosen so that exactly one function in
// server/ can map each of them onto the gRPC status code of the same name.
#pragma once

#include <cassert>
#include <optional>
#include <string>
#include <utility>
#include <variant>

namespace semmap {

enum class StatusCode {
  kOk = 0,
  kInvalidArgument,     // the caller's input is malformed (NaN resolution, bad flag, ...)
  kNotFound,            // a named thing (file, map, class) does not exist
  kAlreadyExists,       // creating something that exists
  kOutOfRange,          // a value beyond a documented bound (coordinate, range, depth)
  kDataLoss,            // a file or record is corrupt or truncated
  kFailedPrecondition,  // the object is in the wrong state for this call
  kResourceExhausted,   // a queue or a limit is full
  kUnimplemented,       // not built (yet)
  kCancelled,           // the caller cancelled
  kDeadlineExceeded,    // the caller's deadline passed
  kIoError,           // the operating system failed a read or write (maps to UNAVAILABLE/INTERNAL)
  kInternal,          // a bug: an invariant did not hold
  kUnauthenticated,   // the call carries no valid credentials (token)
  kPermissionDenied,  // the credentials are valid but do not allow this call
};

/// The name of a code, for messages ("INVALID_ARGUMENT").
const char* StatusCodeName(StatusCode code);

/// The outcome of an operation: ok, or a code plus a message that names the field and the limit.
/// Cheap to copy when ok. Thread-compatible.
class [[nodiscard]] Status {
 public:
  Status() = default;
  Status(StatusCode code, std::string message) : code_(code), message_(std::move(message)) {}

  static Status Ok() { return Status(); }
  static Status InvalidArgument(std::string m) {
    return {StatusCode::kInvalidArgument, std::move(m)};
  }
  static Status NotFound(std::string m) { return {StatusCode::kNotFound, std::move(m)}; }
  static Status AlreadyExists(std::string m) { return {StatusCode::kAlreadyExists, std::move(m)}; }
  static Status OutOfRange(std::string m) { return {StatusCode::kOutOfRange, std::move(m)}; }
  static Status DataLoss(std::string m) { return {StatusCode::kDataLoss, std::move(m)}; }
  static Status FailedPrecondition(std::string m) {
    return {StatusCode::kFailedPrecondition, std::move(m)};
  }
  static Status ResourceExhausted(std::string m) {
    return {StatusCode::kResourceExhausted, std::move(m)};
  }
  static Status Unimplemented(std::string m) { return {StatusCode::kUnimplemented, std::move(m)}; }
  static Status Cancelled(std::string m) { return {StatusCode::kCancelled, std::move(m)}; }
  static Status IoError(std::string m) { return {StatusCode::kIoError, std::move(m)}; }
  static Status Internal(std::string m) { return {StatusCode::kInternal, std::move(m)}; }
  static Status Unauthenticated(std::string m) {
    return {StatusCode::kUnauthenticated, std::move(m)};
  }
  static Status PermissionDenied(std::string m) {
    return {StatusCode::kPermissionDenied, std::move(m)};
  }

  bool ok() const { return code_ == StatusCode::kOk; }
  StatusCode code() const { return code_; }
  const std::string& message() const { return message_; }
  /// "INVALID_ARGUMENT: resolution must be > 0 (got -1)", or "OK".
  std::string ToString() const;

  /// Returns a copy whose message is prefixed with `context: `.
  Status WithContext(const std::string& context) const;

 private:
  StatusCode code_ = StatusCode::kOk;
  std::string message_;
};

/// A value or the Status that explains why there is none.
template <typename T>
class [[nodiscard]] StatusOr {
 public:
  StatusOr(const Status& status) : v_(status) { assert(!status.ok()); }  // NOLINT
  StatusOr(Status&& status) : v_(std::move(status)) {
    assert(!std::get<Status>(v_).ok());
  }                                              // NOLINT
  StatusOr(const T& value) : v_(value) {}        // NOLINT
  StatusOr(T&& value) : v_(std::move(value)) {}  // NOLINT

  bool ok() const { return std::holds_alternative<T>(v_); }
  Status status() const { return ok() ? Status::Ok() : std::get<Status>(v_); }
  T& value() & {
    assert(ok());
    return std::get<T>(v_);
  }
  const T& value() const& {
    assert(ok());
    return std::get<T>(v_);
  }
  T&& value() && {
    assert(ok());
    return std::get<T>(std::move(v_));
  }
  T& operator*() & { return value(); }
  const T& operator*() const& { return value(); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }

 private:
  std::variant<Status, T> v_;
};

}  // namespace semmap

#define SEMMAP_RETURN_IF_ERROR(expr)       \
  do {                                     \
    ::semmap::Status _semmap_s = (expr);   \
    if (!_semmap_s.ok()) return _semmap_s; \
  } while (0)

#define SEMMAP_CONCAT_INNER(a, b) a##b
#define SEMMAP_CONCAT(a, b) SEMMAP_CONCAT_INNER(a, b)
#define SEMMAP_ASSIGN_OR_RETURN(lhs, expr) \
  SEMMAP_ASSIGN_OR_RETURN_IMPL(SEMMAP_CONCAT(_semmap_or_, __LINE__), lhs, expr)
#define SEMMAP_ASSIGN_OR_RETURN_IMPL(tmp, lhs, expr) \
  auto tmp = (expr);                                 \
  if (!tmp.ok()) return tmp.status();                \
  lhs = std::move(tmp).value()
