#include "auth.h"

#include <arpa/inet.h>
#include <fnmatch.h>
#include <openssl/crypto.h>
#include <openssl/evp.h>

#include <algorithm>
#include <cctype>
#include <fstream>
#include <set>
#include <sstream>
#include <stdexcept>

namespace semmap::server {

const char* ScopeName(Scope s) {
  switch (s) {
    case Scope::kRead:
      return "read";
    case Scope::kWrite:
      return "write";
    case Scope::kAdmin:
      return "admin";
  }
  return "?";
}

const std::vector<RpcRule>& AllRpcRules() {
  // The one place that says what each RPC needs (docs/api.md, "Authentication", has the same
  // table for users). Reading a map's contents or state is read; adding scans or spending the
  // classifier's CPU is write; creating and deleting maps and models is admin.
  static const std::vector<RpcRule> kRules = {
      {Rpc::kCreateMap, "CreateMap", Scope::kAdmin, MapTarget::kNamed},
      {Rpc::kGetMap, "GetMap", Scope::kRead, MapTarget::kNamed},
      {Rpc::kListMaps, "ListMaps", Scope::kRead, MapTarget::kListed},
      {Rpc::kDeleteMap, "DeleteMap", Scope::kAdmin, MapTarget::kNamed},
      {Rpc::kIngestScan, "IngestScan", Scope::kWrite, MapTarget::kNamedInStream},
      {Rpc::kGetScanStatus, "GetScanStatus", Scope::kRead, MapTarget::kNamed},
      {Rpc::kQueryPoints, "QueryPoints", Scope::kRead, MapTarget::kNamed},
      {Rpc::kQueryRegion, "QueryRegion", Scope::kRead, MapTarget::kNamed},
      {Rpc::kExportMap, "ExportMap", Scope::kRead, MapTarget::kNamed},
      {Rpc::kWatchMap, "WatchMap", Scope::kRead, MapTarget::kNamed},
      {Rpc::kExtractTraversable, "ExtractTraversable", Scope::kRead, MapTarget::kNamed},
      {Rpc::kPlanPath, "PlanPath", Scope::kRead, MapTarget::kNamed},
      {Rpc::kUploadModel, "UploadModel", Scope::kAdmin, MapTarget::kEvery},
      {Rpc::kListModels, "ListModels", Scope::kRead, MapTarget::kNone},
      {Rpc::kGetModel, "GetModel", Scope::kRead, MapTarget::kNone},
      {Rpc::kDeleteModel, "DeleteModel", Scope::kAdmin, MapTarget::kEvery},
      {Rpc::kClassifyScan, "ClassifyScan", Scope::kWrite, MapTarget::kNone},
  };
  return kRules;
}

const RpcRule& RuleFor(Rpc rpc) {
  const auto& rules = AllRpcRules();
  const auto i = static_cast<size_t>(rpc);
  // The table is in enum order; a rule out of place is a programmer error caught by the tests.
  if (i >= rules.size() || rules[i].rpc != rpc) throw std::logic_error("auth rule table order");
  return rules[i];
}

std::array<uint8_t, 32> Sha256(std::string_view data) {
  std::array<uint8_t, 32> out{};
  unsigned int len = 0;
  if (EVP_Digest(data.data(), data.size(), out.data(), &len, EVP_sha256(), nullptr) != 1 ||
      len != out.size()) {
    throw std::runtime_error("OpenSSL's SHA-256 failed");
  }
  return out;
}

std::string Sha256Hex(std::string_view data) {
  static const char* kHex = "0123456789abcdef";
  std::string hex;
  for (uint8_t b : Sha256(data)) {
    hex += kHex[b >> 4];
    hex += kHex[b & 15];
  }
  return hex;
}

bool TokenEntry::MatchesMap(std::string_view map) const {
  const std::string m(map);
  for (const std::string& p : map_patterns) {
    if (fnmatch(p.c_str(), m.c_str(), 0) == 0) return true;
  }
  return false;
}

bool TokenEntry::CoversEveryMap() const {
  return std::find(map_patterns.begin(), map_patterns.end(), "*") != map_patterns.end();
}

namespace {

int HexValue(char c) {
  if (c >= '0' && c <= '9') return c - '0';
  if (c >= 'a' && c <= 'f') return c - 'a' + 10;
  if (c >= 'A' && c <= 'F') return c - 'A' + 10;
  return -1;
}

bool ValidName(const std::string& n) {
  if (n.empty() || n.size() > 64) return false;
  return std::all_of(n.begin(), n.end(), [](char c) {
    return std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '.' || c == '@' ||
           c == ':' || c == '-';
  });
}

// A pattern may use the characters of map names and fnmatch's `* ? [ ] !`; anything else
// (a quote copied from a shell line, a slash) could never match a map name and is a mistake.
bool ValidPattern(const std::string& p) {
  if (p.empty() || p.size() > 256) return false;
  return std::all_of(p.begin(), p.end(), [](char c) {
    return std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '.' || c == '-' ||
           c == '*' || c == '?' || c == '[' || c == ']' || c == '!';
  });
}

}  // namespace

std::string Quoted(std::string_view s) {
  std::string out = "'";
  for (size_t i = 0; i < s.size() && i < 128; ++i) {
    const unsigned char c = static_cast<unsigned char>(s[i]);
    out += (c >= 0x20 && c < 0x7f) ? static_cast<char>(c) : '?';
  }
  if (s.size() > 128) out += "...";
  return out + "'";
}

namespace {

std::string Patterns(const TokenEntry& t) {
  std::string s;
  for (const auto& p : t.map_patterns) s += (s.empty() ? "" : ",") + p;
  return s;
}

}  // namespace

StatusOr<std::vector<TokenEntry>> ParseTokenFile(std::string_view text, const std::string& source) {
  std::vector<TokenEntry> out;
  std::set<std::string> names;
  std::set<std::array<uint8_t, 32>> hashes;
  std::istringstream in{std::string(text)};
  std::string line;
  int number = 0;
  while (std::getline(in, line)) {
    ++number;
    const std::string where = source + ":" + std::to_string(number) + ": ";
    const size_t hash_mark = line.find('#');
    if (hash_mark != std::string::npos) line.resize(hash_mark);
    std::istringstream fields(line);
    std::vector<std::string> f;
    for (std::string w; fields >> w;) f.push_back(w);
    if (f.empty()) continue;
    if (f.size() != 4) {
      return Status::InvalidArgument(where + "expected 4 fields 'NAME SCOPE MAPS SHA256', got " +
                                     std::to_string(f.size()));
    }
    TokenEntry e;
    e.name = f[0];
    if (!ValidName(e.name)) {
      return Status::InvalidArgument(where + "NAME must be 1 to 64 of [A-Za-z0-9_.@:-] (got " +
                                     Quoted(e.name) + ")");
    }
    if (!names.insert(e.name).second) {
      return Status::InvalidArgument(where + "the name " + Quoted(e.name) + " is used twice");
    }
    if (f[1] == "read") {
      e.scope = Scope::kRead;
    } else if (f[1] == "write") {
      e.scope = Scope::kWrite;
    } else if (f[1] == "admin") {
      e.scope = Scope::kAdmin;
    } else {
      return Status::InvalidArgument(where + "SCOPE must be read, write or admin (got " +
                                     Quoted(f[1]) + ")");
    }
    std::string pattern;
    std::istringstream maps(f[2]);
    while (std::getline(maps, pattern, ',')) {
      if (!ValidPattern(pattern)) {
        return Status::InvalidArgument(
            where + "MAPS must be comma-separated patterns of [A-Za-z0-9_.-*?[]!] (got " +
            Quoted(f[2]) + ")");
      }
      e.map_patterns.push_back(pattern);
    }
    if (e.map_patterns.empty() || f[2].back() == ',') {
      return Status::InvalidArgument(where + "MAPS has an empty pattern (got " + Quoted(f[2]) +
                                     ")");
    }
    if (f[3].size() != 64) {
      return Status::InvalidArgument(where + "SHA256 must be 64 hex digits (got " +
                                     std::to_string(f[3].size()) +
                                     " characters): the file holds the token's hash, not the "
                                     "token");
    }
    for (size_t i = 0; i < 32; ++i) {
      const int hi = HexValue(f[3][2 * i]), lo = HexValue(f[3][2 * i + 1]);
      if (hi < 0 || lo < 0) {
        return Status::InvalidArgument(where + "SHA256 must be 64 hex digits");
      }
      e.sha256[i] = static_cast<uint8_t>(hi * 16 + lo);
    }
    if (!hashes.insert(e.sha256).second) {
      return Status::InvalidArgument(where + "the token of " + Quoted(e.name) +
                                     " is listed twice (the same SHA256 as an earlier line)");
    }
    out.push_back(std::move(e));
  }
  if (out.empty()) {
    return Status::InvalidArgument(source + ": holds no token (every call would be refused)");
  }
  return out;
}

bool IsLoopbackListenAddress(std::string_view listen) {
  if (listen.rfind("unix:", 0) == 0 || listen.rfind("unix-abstract:", 0) == 0) return true;
  std::string host;
  if (!listen.empty() && listen.front() == '[') {
    const size_t close = listen.find(']');
    if (close == std::string_view::npos || close + 1 >= listen.size() || listen[close + 1] != ':') {
      return false;
    }
    host = std::string(listen.substr(1, close - 1));
    in6_addr a6{};
    if (inet_pton(AF_INET6, host.c_str(), &a6) != 1) return false;
    if (IN6_IS_ADDR_LOOPBACK(&a6)) return true;
    // ::ffff:127.x.y.z: an IPv4 loopback address in IPv6 form.
    return IN6_IS_ADDR_V4MAPPED(&a6) && a6.s6_addr[12] == 127;
  }
  const size_t colon = listen.rfind(':');
  if (colon == std::string_view::npos) return false;
  host = std::string(listen.substr(0, colon));
  if (host.find(':') != std::string::npos) return false;  // an IPv6 address without brackets
  std::string lower = host;
  std::transform(lower.begin(), lower.end(), lower.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  if (lower == "localhost") return true;
  in_addr a4{};
  if (inet_pton(AF_INET, host.c_str(), &a4) != 1) return false;  // a host name, or empty
  return (ntohl(a4.s_addr) >> 24) == 127;
}

std::string_view Caller::token_name() const {
  if (token_ == nullptr) return "-";
  return token_->name;  // (a ?: with "-" would make a temporary std::string)
}

Status Caller::PermitMap(std::string_view rpc_name, std::string_view map) const {
  if (token_ == nullptr || token_->MatchesMap(map)) return Status::Ok();
  return Status::PermissionDenied("token " + Quoted(token_->name) + " may not call " +
                                  std::string(rpc_name) + " on map " + Quoted(map) +
                                  " (its maps: " + Patterns(*token_) + ")");
}

bool Caller::MayRead(std::string_view map) const {
  return token_ == nullptr || token_->MatchesMap(map);
}

bool Caller::MayReadEveryMap() const { return token_ == nullptr || token_->CoversEveryMap(); }

StatusOr<std::unique_ptr<Authorizer>> Authorizer::Load(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::NotFound("--auth-tokens " + path + ": cannot open the file");
  std::stringstream ss;
  ss << in.rdbuf();
  if (in.bad()) return Status::IoError("--auth-tokens " + path + ": read failed");
  SEMMAP_ASSIGN_OR_RETURN(auto tokens, ParseTokenFile(ss.str(), path));
  return std::make_unique<Authorizer>(std::move(tokens));
}

const TokenEntry* Authorizer::Find(std::string_view token) const {
  const std::array<uint8_t, 32> digest = Sha256(token);
  const TokenEntry* found = nullptr;
  // Every entry is compared (no early exit), each comparison in constant time.
  for (const TokenEntry& e : tokens_) {
    const bool same = CRYPTO_memcmp(digest.data(), e.sha256.data(), digest.size()) == 0;
    if (same) found = &e;
  }
  return found;
}

StatusOr<Caller> Authorizer::Authorize(const std::string_view* authorization, Rpc rpc,
                                       std::string_view map) const {
  const RpcRule& rule = RuleFor(rpc);
  if (authorization == nullptr) {
    return Status::Unauthenticated(
        "this server requires a token: send the metadata 'authorization: Bearer TOKEN'");
  }
  // RFC 6750: the scheme is case-insensitive, one space, then the token.
  constexpr std::string_view kScheme = "bearer ";
  std::string_view value = *authorization;
  bool bearer = value.size() > kScheme.size();
  for (size_t i = 0; bearer && i < kScheme.size(); ++i) {
    bearer = std::tolower(static_cast<unsigned char>(value[i])) == kScheme[i];
  }
  if (!bearer) {
    return Status::Unauthenticated("the authorization metadata must be 'Bearer TOKEN'");
  }
  const TokenEntry* token = Find(value.substr(kScheme.size()));
  if (token == nullptr) return Status::Unauthenticated("the token is not valid");
  if (token->scope < rule.scope) {
    return Status::PermissionDenied("token " + Quoted(token->name) + " has scope " +
                                    ScopeName(token->scope) + "; " + std::string(rule.name) +
                                    " needs " + ScopeName(rule.scope));
  }
  const Caller caller(token);
  switch (rule.target) {
    case MapTarget::kNamed:
      SEMMAP_RETURN_IF_ERROR(caller.PermitMap(rule.name, map));
      break;
    case MapTarget::kEvery:
      if (!token->CoversEveryMap()) {
        return Status::PermissionDenied(
            "token " + Quoted(token->name) + " may not call " + std::string(rule.name) +
            ": a model may serve any map, so it needs the map pattern '*' (its maps: " +
            Patterns(*token) + ")");
      }
      break;
    case MapTarget::kNamedInStream:
    case MapTarget::kListed:
    case MapTarget::kNone:
      break;
  }
  return caller;
}

}  // namespace semmap::server
