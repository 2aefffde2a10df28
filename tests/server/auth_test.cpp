// The authorization module alone (no gRPC): the token file, SHA-256, the per-RPC table, the
// decisions for each scope and map pattern, and which listen addresses count as loopback.
#include "auth.h"

#include <gtest/gtest.h>

#include <set>

#include "semmap/server/server.h"

namespace semmap::server {
namespace {

const std::string kZeros(64, '0');

std::string Line(const std::string& name, const std::string& scope, const std::string& maps,
                 const std::string& token) {
  return name + " " + scope + " " + maps + " " + Sha256Hex(token) + "\n";
}

TEST(Sha256Test, MatchesTheFipsTestVectors) {
  // FIPS 180-2, appendix B.1 and B.2, and the empty message.
  EXPECT_EQ(Sha256Hex("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  EXPECT_EQ(Sha256Hex("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq"),
            "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
  EXPECT_EQ(Sha256Hex(""), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
}

TEST(TokenFileTest, ParsesEntriesSkippingCommentsAndBlankLines) {
  const std::string text = "# semmap tokens\n\n" + Line("robot-7", "write", "field-*,lab", "t1") +
                           "  \t\n" + Line("ops@site", "admin", "*", "t2") +
                           "viewer read lab[12] " + Sha256Hex("t3") + "  # trailing comment\n";
  auto t = ParseTokenFile(text, "tokens");
  ASSERT_TRUE(t.ok()) << t.status().ToString();
  ASSERT_EQ(t->size(), 3u);
  EXPECT_EQ((*t)[0].name, "robot-7");
  EXPECT_EQ((*t)[0].scope, Scope::kWrite);
  EXPECT_EQ((*t)[0].map_patterns, (std::vector<std::string>{"field-*", "lab"}));
  EXPECT_EQ((*t)[0].sha256, Sha256("t1"));
  EXPECT_EQ((*t)[1].scope, Scope::kAdmin);
  EXPECT_TRUE((*t)[1].CoversEveryMap());
  EXPECT_FALSE((*t)[0].CoversEveryMap());
  EXPECT_EQ((*t)[2].name, "viewer");
  EXPECT_TRUE((*t)[2].MatchesMap("lab2"));
  EXPECT_FALSE((*t)[2].MatchesMap("lab3"));
}

TEST(TokenFileTest, UpperCaseHexIsTheSameHash) {
  std::string hex = Sha256Hex("tok");
  for (char& c : hex) c = static_cast<char>(std::toupper(static_cast<unsigned char>(c)));
  auto t = ParseTokenFile("a read * " + hex + "\n", "f");
  ASSERT_TRUE(t.ok()) << t.status().ToString();
  EXPECT_EQ((*t)[0].sha256, Sha256("tok"));
}

TEST(TokenFileTest, AMalformedLineIsRefusedNamingTheFileAndLine) {
  const std::string good = Line("a", "read", "*", "x");
  struct Case {
    std::string line;
    std::string says;
  } cases[] = {
      {"b read *\n", "expected 4 fields"},
      {"b read * " + kZeros + " extra\n", "expected 4 fields"},
      {"b superuser * " + kZeros + "\n", "SCOPE must be read, write or admin"},
      {"b READ * " + kZeros + "\n", "SCOPE must be"},
      {"b read * secret-token\n", "SHA256 must be 64 hex digits"},
      {"b read * " + std::string(63, 'a') + "g\n", "SHA256 must be 64 hex digits"},
      {"b read a,,c " + kZeros + "\n", "MAPS must be"},
      {"b read a, " + kZeros + "\n", "MAPS has an empty pattern"},
      {"b read 'field-*' " + kZeros + "\n", "MAPS must be"},
      {"b/c read * " + kZeros + "\n", "NAME must be"},
      {std::string(65, 'n') + " read * " + kZeros + "\n", "NAME must be"},
      {"a read * " + kZeros + "\n", "the name 'a' is used twice"},
      {Line("b", "read", "*", "x"), "listed twice"},
  };
  for (const Case& c : cases) {
    auto t = ParseTokenFile("# header\n" + good + c.line, "/etc/semmap/tokens");
    ASSERT_FALSE(t.ok()) << c.line;
    EXPECT_EQ(t.status().code(), StatusCode::kInvalidArgument);
    EXPECT_NE(t.status().message().find("/etc/semmap/tokens:3: "), std::string::npos)
        << t.status().message();
    EXPECT_NE(t.status().message().find(c.says), std::string::npos) << t.status().message();
  }
}

TEST(TokenFileTest, AFileWithoutTokensIsRefused) {
  auto t = ParseTokenFile("# nothing yet\n\n", "tokens");
  ASSERT_FALSE(t.ok());
  EXPECT_NE(t.status().message().find("holds no token"), std::string::npos);
}

TEST(TokenFileTest, LoadNamesAMissingFile) {
  auto a = Authorizer::Load("/nonexistent/semmap-tokens");
  ASSERT_FALSE(a.ok());
  EXPECT_EQ(a.status().code(), StatusCode::kNotFound);
  EXPECT_NE(a.status().message().find("--auth-tokens /nonexistent/semmap-tokens"),
            std::string::npos);
}

TEST(RpcRuleTest, TableIsInEnumOrderWithUniqueNames) {
  std::set<std::string_view> names;
  for (size_t i = 0; i < AllRpcRules().size(); ++i) {
    const RpcRule& r = AllRpcRules()[i];
    EXPECT_EQ(static_cast<size_t>(r.rpc), i) << r.name;
    EXPECT_EQ(&RuleFor(r.rpc), &r);
    EXPECT_TRUE(names.insert(r.name).second) << r.name;
  }
  EXPECT_EQ(names.size(), 17u);  // every RPC of MapService (auth_server_test checks the proto)
}

class AuthorizerTest : public ::testing::Test {
 protected:
  AuthorizerTest()
      : auth_(*ParseTokenFile(Line("reader", "read", "field-*", "r-token") +
                                  Line("writer", "write", "field-*,lab", "w-token") +
                                  Line("admin", "admin", "field-*", "a-token") +
                                  Line("root", "admin", "*", "root-token"),
                              "tokens")) {}

  Status Decide(const std::string& header, Rpc rpc, const std::string& map = "field-1") {
    const std::string_view h = header;
    return auth_.Authorize(&h, rpc, map).status();
  }

  Authorizer auth_;
};

TEST_F(AuthorizerTest, FindsATokenByItsHashOnly) {
  ASSERT_NE(auth_.Find("w-token"), nullptr);
  EXPECT_EQ(auth_.Find("w-token")->name, "writer");
  EXPECT_EQ(auth_.Find("w-toke"), nullptr);
  EXPECT_EQ(auth_.Find("w-tokenx"), nullptr);
  EXPECT_EQ(auth_.Find(Sha256Hex("w-token")), nullptr);  // the hash itself is not a token
  EXPECT_EQ(auth_.Find(""), nullptr);
}

TEST_F(AuthorizerTest, MissingMalformedOrUnknownTokensAreUnauthenticated) {
  auto none = auth_.Authorize(nullptr, Rpc::kGetMap, "field-1");
  EXPECT_EQ(none.status().code(), StatusCode::kUnauthenticated);
  EXPECT_NE(none.status().message().find("authorization: Bearer TOKEN"), std::string::npos);
  for (const std::string h : {"r-token", "Basic r-token", "Bearer", "Bearer ", "Bearer  r-token",
                              "Bearer wrong", "Bearer r-token "}) {
    EXPECT_EQ(Decide(h, Rpc::kGetMap).code(), StatusCode::kUnauthenticated) << h;
  }
  EXPECT_TRUE(Decide("Bearer r-token", Rpc::kGetMap).ok());
  EXPECT_TRUE(Decide("bearer r-token", Rpc::kGetMap).ok());  // the scheme is case-insensitive
}

TEST_F(AuthorizerTest, EachScopeAllowsExactlyTheRpcsAtOrBelowIt) {
  const std::pair<std::string, Scope> tokens[] = {{"Bearer r-token", Scope::kRead},
                                                  {"Bearer w-token", Scope::kWrite},
                                                  {"Bearer root-token", Scope::kAdmin}};
  for (const auto& [header, scope] : tokens) {
    for (const RpcRule& rule : AllRpcRules()) {
      const Status s = Decide(header, rule.rpc);
      if (scope >= rule.scope) {
        EXPECT_TRUE(s.ok()) << header << " " << rule.name << ": " << s.ToString();
      } else {
        EXPECT_EQ(s.code(), StatusCode::kPermissionDenied) << header << " " << rule.name;
        EXPECT_NE(s.message().find(std::string(rule.name) + " needs " + ScopeName(rule.scope)),
                  std::string::npos)
            << s.message();
      }
    }
  }
}

TEST_F(AuthorizerTest, MapPatternsDecideTheNamedMapRpcs) {
  EXPECT_TRUE(Decide("Bearer r-token", Rpc::kQueryPoints, "field-12").ok());
  const Status other = Decide("Bearer r-token", Rpc::kQueryPoints, "lab");
  EXPECT_EQ(other.code(), StatusCode::kPermissionDenied);
  EXPECT_EQ(other.message(),
            "token 'reader' may not call QueryPoints on map 'lab' (its maps: field-*)");
  EXPECT_TRUE(Decide("Bearer w-token", Rpc::kDeleteMap, "lab").code() ==
              StatusCode::kPermissionDenied);  // scope first: write may not delete
  EXPECT_TRUE(Decide("Bearer a-token", Rpc::kCreateMap, "field-new").ok());
  EXPECT_EQ(Decide("Bearer a-token", Rpc::kCreateMap, "other").code(),
            StatusCode::kPermissionDenied);
  // ListMaps and the model reads name no map: any map pattern will do.
  EXPECT_TRUE(Decide("Bearer r-token", Rpc::kListMaps, "").ok());
  EXPECT_TRUE(Decide("Bearer r-token", Rpc::kGetModel, "any-model").ok());
}

TEST_F(AuthorizerTest, IngestScanChecksTheScopeFirstAndTheHeadersMapLater) {
  const std::string_view h = "Bearer w-token";
  auto caller = auth_.Authorize(&h, Rpc::kIngestScan, "");
  ASSERT_TRUE(caller.ok()) << caller.status().ToString();
  EXPECT_EQ(caller->token_name(), "writer");
  EXPECT_TRUE(caller->PermitMap("IngestScan", "lab").ok());
  EXPECT_EQ(caller->PermitMap("IngestScan", "town").code(), StatusCode::kPermissionDenied);
  EXPECT_EQ(Decide("Bearer r-token", Rpc::kIngestScan, "").code(), StatusCode::kPermissionDenied);
}

TEST_F(AuthorizerTest, ModelAdministrationNeedsAdminOnEveryMap) {
  EXPECT_TRUE(Decide("Bearer root-token", Rpc::kUploadModel, "").ok());
  EXPECT_TRUE(Decide("Bearer root-token", Rpc::kDeleteModel, "m").ok());
  const Status s = Decide("Bearer a-token", Rpc::kUploadModel, "");
  EXPECT_EQ(s.code(), StatusCode::kPermissionDenied);
  EXPECT_NE(s.message().find("needs the map pattern '*'"), std::string::npos) << s.message();
  EXPECT_EQ(Decide("Bearer a-token", Rpc::kDeleteModel, "m").code(), StatusCode::kPermissionDenied);
}

TEST_F(AuthorizerTest, MayReadFiltersByPatternAndAnUnrestrictedCallerReadsAll) {
  const std::string_view h = "Bearer r-token";
  auto caller = auth_.Authorize(&h, Rpc::kListMaps, "");
  ASSERT_TRUE(caller.ok());
  EXPECT_TRUE(caller->MayRead("field-a"));
  EXPECT_FALSE(caller->MayRead("lab"));
  EXPECT_FALSE(caller->MayRead("xfield-a"));  // a pattern matches the whole name
  const Caller anyone = Caller::Unrestricted();
  EXPECT_FALSE(anyone.has_token());
  EXPECT_TRUE(anyone.MayRead("lab"));
  EXPECT_TRUE(anyone.PermitMap("QueryPoints", "lab").ok());
}

TEST_F(AuthorizerTest, MessagesQuoteClientStringsPrintably) {
  const Status s = Decide("Bearer r-token", Rpc::kGetMap, "lab\n[admin] evil");
  EXPECT_EQ(s.message().find('\n'), std::string::npos) << s.message();
  EXPECT_NE(s.message().find("'lab?[admin] evil'"), std::string::npos) << s.message();
}

TEST(ListenAddressTest, OnlyLoopbackAddressesAndLocalSocketsCountAsLoopback) {
  for (const char* a :
       {"127.0.0.1:50051", "127.0.0.1:0", "127.1.2.3:80", "localhost:50051", "LocalHost:1",
        "[::1]:50051", "[::ffff:127.0.0.1]:5", "unix:/run/s.sock", "unix-abstract:semmap"}) {
    EXPECT_TRUE(IsLoopbackListenAddress(a)) << a;
  }
  for (const char* a :
       {"0.0.0.0:50051", "[::]:50051", ":50051", "10.0.0.5:50051", "128.0.0.1:1",
        "192.168.1.2:50051", "[::ffff:10.0.0.1]:5", "[fe80::1]:5", "robot-host:50051",
        "localhost.example.com:5", "::1:50051", "[::1]", "127.0.0.1", "dns:///localhost:5"}) {
    EXPECT_FALSE(IsLoopbackListenAddress(a)) << a;
  }
}

TEST(ServerOptionsTest, NonLoopbackNeedsTlsAndTokensUnlessInsecure) {
  ServerOptions o;
  o.data_dir = "d";
  o.listen = "0.0.0.0:50051";
  Status s = o.Validate();
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("TLS (--tls-cert, --tls-key) and tokens (--auth-tokens)"),
            std::string::npos)
      << s.message();
  EXPECT_NE(s.message().find("--insecure"), std::string::npos);
  o.tls_cert = "c";
  o.tls_key = "k";
  s = o.Validate();
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("tokens (--auth-tokens) are not configured"), std::string::npos)
      << s.message();
  o.auth_tokens_file = "t";
  EXPECT_TRUE(o.Validate().ok());
  o.tls_cert.clear();
  o.tls_key.clear();
  EXPECT_FALSE(o.Validate().ok());
  o.insecure = true;
  EXPECT_TRUE(o.Validate().ok());
  o.auth_tokens_file.clear();
  EXPECT_TRUE(o.Validate().ok());
  // Loopback needs nothing.
  ServerOptions local;
  local.data_dir = "d";
  local.listen = "[::1]:0";
  EXPECT_TRUE(local.Validate().ok());
}

TEST(ServerOptionsTest, TlsFilesGoTogether) {
  ServerOptions o;
  o.data_dir = "d";
  o.tls_cert = "c";
  EXPECT_NE(o.Validate().message().find("--tls-cert and --tls-key go together"), std::string::npos);
  o.tls_cert.clear();
  o.tls_client_ca = "ca";
  EXPECT_NE(o.Validate().message().find("--tls-client-ca needs --tls-cert and --tls-key"),
            std::string::npos);
}

}  // namespace
}  // namespace semmap::server
