// Who may call what: the bearer tokens of `--auth-tokens`, their scopes and map patterns, and the
// one table that says which scope each RPC of semmap.v1.MapService needs. No gRPC here: the
// service reads the `authorization` metadata and asks Authorizer; the decision is made (and
// unit-tested) in this module alone.
//
// The token file: one token a line, `NAME SCOPE MAPS SHA256`, fields separated by blanks; `#`
// starts a comment, blank lines are skipped.
//   NAME    1..64 of [A-Za-z0-9_.@:-], unique: it names the token in the log.
//   SCOPE   read | write | admin (each includes the ones before it).
//   MAPS    comma-separated fnmatch(3) patterns of map names (`*`, `field-?`, `lab[12]`).
//   SHA256  64 hex digits: the SHA-256 of the token's bytes. The file never holds a token, so
//           reading it does not give one away.
// Thread safety: an Authorizer and the Callers it returns are immutable, safe to share.
#pragma once

#include <array>
#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "semmap/mapstore/status.h"

namespace semmap::server {

enum class Scope : uint8_t { kRead = 1, kWrite = 2, kAdmin = 3 };

/// "read", "write", "admin".
const char* ScopeName(Scope s);

/// Every RPC of semmap.v1.MapService. The health and reflection services are not here: they
/// answer without a token.
enum class Rpc : uint8_t {
  kCreateMap,
  kGetMap,
  kListMaps,
  kDeleteMap,
  kIngestScan,
  kGetScanStatus,
  kQueryPoints,
  kQueryRegion,
  kExportMap,
  kWatchMap,
  kExtractTraversable,
  kPlanPath,
  kUploadModel,
  kListModels,
  kGetModel,
  kDeleteModel,
  kClassifyScan,
};

/// Which maps a call touches, and so which of the token's patterns must match.
enum class MapTarget : uint8_t {
  kNamed,          // the map named in the request
  kNamedInStream,  // the map named in the first message of the stream (IngestScan's header):
                   // Caller::PermitMap checks it once it has arrived, before the map is looked up
  kListed,         // ListMaps: any token of the scope; the answer holds only the maps it may read
  kNone,           // about no map (ListModels, GetModel, ClassifyScan): any token of the scope
  kEvery,          // UploadModel, DeleteModel: a model may serve any map, so the token needs the
                   // pattern `*` itself
};

struct RpcRule {
  Rpc rpc;
  std::string_view name;  // the method name in the proto ("CreateMap")
  Scope scope;            // the least scope that may call it
  MapTarget target;
};

/// The rule of `rpc`; every Rpc has exactly one.
const RpcRule& RuleFor(Rpc rpc);
/// Every rule, in the proto's order.
const std::vector<RpcRule>& AllRpcRules();

/// `s` in single quotes for a message or a log line: at most 128 characters, each outside
/// printable ASCII replaced by '?' (map names in requests come from anyone who reaches the port).
std::string Quoted(std::string_view s);

/// SHA-256 of `data` (OpenSSL's libcrypto).
std::array<uint8_t, 32> Sha256(std::string_view data);
/// Lower-case hex of SHA-256(data).
std::string Sha256Hex(std::string_view data);

/// One line of the token file.
struct TokenEntry {
  std::string name;
  Scope scope = Scope::kRead;
  std::vector<std::string> map_patterns;
  std::array<uint8_t, 32> sha256{};

  /// Some pattern matches `map` (fnmatch without flags).
  bool MatchesMap(std::string_view map) const;
  /// One of the patterns is `*` (the token may touch every map, present and future).
  bool CoversEveryMap() const;
};

/// Parses a token file's text. INVALID_ARGUMENT naming `source`, the line number and what is
/// wrong for a malformed line, a duplicate name or a duplicate hash; an empty table (only
/// comments) is INVALID_ARGUMENT too, since it would refuse every call.
StatusOr<std::vector<TokenEntry>> ParseTokenFile(std::string_view text, const std::string& source);

/// Whether `listen` (as gRPC's ServerBuilder takes it) can only be reached from this machine:
/// an IPv4 address in 127.0.0.0/8, `[::1]` (or an IPv4-mapped loopback `[::ffff:127.x.y.z]`),
/// the name `localhost`, or a Unix socket (`unix:PATH`, `unix-abstract:NAME`). Everything else
/// is not: `0.0.0.0:` and `[::]:` (every interface), an empty host (`:50051`, every interface),
/// any other host name (its addresses are not ours to vouch for), another address.
bool IsLoopbackListenAddress(std::string_view listen);

/// The identity of one call and what it may do. Cheap to copy.
class Caller {
 public:
  /// The caller when no token file is configured: every call is allowed.
  static Caller Unrestricted() { return Caller(nullptr); }
  explicit Caller(const TokenEntry* token) : token_(token) {}

  /// False when authentication is off (no token file).
  bool has_token() const { return token_ != nullptr; }
  /// The token's name, or "-" when authentication is off.
  std::string_view token_name() const;

  /// PERMISSION_DENIED unless the token's patterns match `map` (the call's scope was checked
  /// when the caller was authorized). Says nothing about whether the map exists.
  Status PermitMap(std::string_view rpc_name, std::string_view map) const;
  /// The token has at least read scope and a pattern matching `map` (ListMaps' filter, and the
  /// maps named in model answers).
  bool MayRead(std::string_view map) const;
  /// MayRead holds for every map, present and future (no token file, or the pattern `*`): what
  /// an answer about the whole store (its size) needs.
  bool MayReadEveryMap() const;

 private:
  const TokenEntry* token_;  // null: unrestricted; else owned by the Authorizer, which outlives
                             // every call
};

/// The tokens of one file and the decisions over them.
class Authorizer {
 public:
  explicit Authorizer(std::vector<TokenEntry> tokens) : tokens_(std::move(tokens)) {}

  /// Reads and parses the token file at `path` (errors name the path and line).
  static StatusOr<std::unique_ptr<Authorizer>> Load(const std::string& path);

  size_t size() const { return tokens_.size(); }

  /// The token whose hash is SHA-256(`token`), or null. Hashes first and compares every entry's
  /// digest in constant time (CRYPTO_memcmp), so the time taken does not depend on how much of a
  /// guess matches a stored hash.
  const TokenEntry* Find(std::string_view token) const;

  /// The decision for one call. `authorization` is the `authorization` metadata (null when the
  /// call has none). UNAUTHENTICATED when it is missing, not `Bearer TOKEN`, or an unknown token;
  /// PERMISSION_DENIED when the token's scope is below the RPC's, or (MapTarget::kNamed) no
  /// pattern matches `map`, or (kEvery) the token lacks the pattern `*`. `map` is ignored for
  /// the other targets. Never looks at the maps that exist.
  StatusOr<Caller> Authorize(const std::string_view* authorization, Rpc rpc,
                             std::string_view map) const;

 private:
  std::vector<TokenEntry> tokens_;
};

}  // namespace semmap::server
