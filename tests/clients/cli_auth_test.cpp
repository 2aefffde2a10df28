// The CLI against a server with TLS and tokens: a real `semmap serve` process on a free
// loopback port (certificates made by `openssl` at run time, a token file of SHA-256 hashes),
// driven through the real binary with --token / --tls-ca and their environment variables.
#include <signal.h>
#include <stdlib.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <fstream>
#include <string>
#include <thread>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "clients/cli_fixture.h"
#include "test_pki.h"

namespace {

using nlohmann::json;
using semmap::cli_testing::ReadAll;
using semmap::cli_testing::RunResult;

// The tokens and their SHA-256 (`printf %s TOKEN | sha256sum`), as an operator writes the file.
constexpr const char* kRootToken = "root-token-4";
constexpr const char* kReaderToken = "reader-token-1";
constexpr const char* kWriterToken = "writer-token-2";
constexpr const char* kTokenFile =
    "# NAME SCOPE MAPS SHA256\n"
    "reader read * 8ed7a3cb498a69b97157eb5c685b8831eabdc118fce9a4c75425920ab3ddf6e0\n"
    "writer write field-* 920157e3a5cc2f007d7f1fd4d1a696f7b4b6b32e81b2181d7fd485ef70992148\n"
    "root admin * 1dd46ed43c75747546962d12d1922a27d8698e2e87a5730e938a63e2992f76fb\n";

// Sets an environment variable for the scope of one test (the CLI children inherit it).
class ScopedEnv {
 public:
  ScopedEnv(const char* name, const std::string& value) : name_(name) {
    setenv(name, value.c_str(), 1);
  }
  ~ScopedEnv() { unsetenv(name_); }

 private:
  const char* name_;
};

class CliAuthTest : public semmap::cli_testing::CliDirTest {
 protected:
  CliAuthTest() : CliDirTest("semmap_cli_auth_test") {}

  void SetUp() override {
    CliDirTest::SetUp();
    // No setting of the developer's shell may leak into the runs.
    for (const char* v :
         {"SEMMAP_TOKEN", "SEMMAP_TLS_CA", "SEMMAP_TLS_CERT", "SEMMAP_TLS_KEY", "SEMMAP_SERVER"}) {
      unsetenv(v);
    }
    const std::string err = semmap::testing_util::MakeTestPki(dir_, &pki_);
    ASSERT_TRUE(err.empty()) << err;
    std::ofstream(Path("tokens")) << kTokenFile;
  }
  void TearDown() override {
    if (server_pid_ > 0) {
      kill(server_pid_, SIGTERM);
      semmap::cli_testing::WaitExit(server_pid_);
    }
    CliDirTest::TearDown();
  }

  // `semmap serve` with TLS and the tokens (plus `extra`); waits for its port.
  void StartServer(const std::vector<std::string>& extra = {}) {
    std::vector<std::string> args = {"serve",         "--listen",       "127.0.0.1:0",
                                     "--data-dir",    Path("data"),     "--json",
                                     "--tls-cert",    pki_.server_cert, "--tls-key",
                                     pki_.server_key, "--auth-tokens",  Path("tokens")};
    args.insert(args.end(), extra.begin(), extra.end());
    server_pid_ = semmap::cli_testing::Spawn(args, dir_, Path(".serve.out"), Path(".serve.err"));
    ASSERT_GT(server_pid_, 0);
    for (int i = 0; i < 1500; ++i) {
      const std::string out = ReadAll(Path(".serve.out"));
      if (out.find('\n') != std::string::npos) {
        const json j = json::parse(out.substr(0, out.find('\n')), nullptr, false);
        ASSERT_FALSE(j.is_discarded()) << out;
        port_ = std::to_string(j["port"].get<int>());
        server_ = "127.0.0.1:" + port_;
        return;
      }
      int status = 0;
      if (waitpid(server_pid_, &status, WNOHANG) == server_pid_) {
        server_pid_ = -1;
        FAIL() << "semmap serve exited early: " << ReadAll(Path(".serve.err"));
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    FAIL() << "semmap serve did not report its port: " << ReadAll(Path(".serve.err"));
  }

  RunResult ExpectFailure(const std::vector<std::string>& args, int code, const std::string& says) {
    RunResult r = Run(args);
    EXPECT_EQ(r.exit_code, code) << "stderr: " << r.err;
    EXPECT_EQ(r.out, "");
    EXPECT_NE(r.err.find(says), std::string::npos) << r.err;
    return r;
  }

  semmap::testing_util::TestPki pki_;
  pid_t server_pid_ = -1;
  std::string port_, server_;
};

TEST_F(CliAuthTest, OnlineCommandsTakeTokenAndTlsCaFlags) {
  StartServer();
  // Plaintext to a TLS server: unreachable (7).
  ExpectFailure({"maps", "list", "--server", server_}, 7, "semmap: UNAVAILABLE: ");
  // TLS but no token: 8.
  ExpectFailure({"maps", "list", "--server", server_, "--tls-ca", pki_.ca}, 8,
                "semmap: UNAUTHENTICATED: ");
  ExpectFailure({"maps", "list", "--server", server_, "--tls-ca", pki_.ca, "--token", "nope"}, 8,
                "semmap: UNAUTHENTICATED: the token is not valid");
  const json made =
      RunJson({"maps", "create", "--server", server_, "--tls-ca", pki_.ca, "--token", kRootToken,
               "field-1", "--resolution", "0.2", "--labels", "ground", "--json"});
  EXPECT_EQ(made["name"], "field-1");
  // The certificate names localhost too.
  const json listed = RunJson({"maps", "list", "--server", "localhost:" + port_, "--tls-ca",
                               pki_.ca, "--token", kReaderToken, "--json"});
  ASSERT_EQ(listed["maps"].size(), 1u);
  EXPECT_EQ(listed["maps"][0]["name"], "field-1");
  // A reader may not delete: 8, and the map stays.
  ExpectFailure({"maps", "delete", "--server", server_, "--tls-ca", pki_.ca, "--token",
                 kReaderToken, "field-1"},
                8,
                "semmap: PERMISSION_DENIED: token 'reader' has scope read; DeleteMap needs admin");
  // A writer ingests into field-*, and queries.
  std::ofstream(Path("scan.xyz")) << "3 0 1 1\n3 0.1 1 1\n3 0.2 1 1\n";
  const json in =
      RunJson({"ingest", "--server", server_, "--tls-ca", pki_.ca, "--token", kWriterToken, "--map",
               "field-1", "--origin", "0,0,1", "--wait", "--json", Path("scan.xyz")});
  EXPECT_EQ(in["acknowledged"], 1);
  EXPECT_EQ(in["integrated"], 1);
  const json q = RunJson({"query", "--server", server_, "--tls-ca", pki_.ca, "--token",
                          kWriterToken, "--map", "field-1", "--point", "3,0,1", "--json"});
  EXPECT_EQ(q["state"], "occupied") << q.dump();
  const json st = RunJson(
      {"status", "--server", server_, "--tls-ca", pki_.ca, "--token", kReaderToken, "--json"});
  EXPECT_EQ(st["health"], "SERVING");
  // The whole store's size counts every map: for a token that may read them all only.
  EXPECT_TRUE(st.contains("store")) << st.dump();
  EXPECT_FALSE(RunJson({"status", "--server", server_, "--tls-ca", pki_.ca, "--token", kWriterToken,
                        "--json"})
                   .contains("store"));
  EXPECT_TRUE(RunJson({"maps", "delete", "--server", server_, "--tls-ca", pki_.ca, "--token",
                       kRootToken, "field-1", "--json"})
                  .contains("deleted"));
}

TEST_F(CliAuthTest, TheEnvironmentGivesTokenAndCaAndFlagsWinOverIt) {
  StartServer();
  RunJson({"maps", "create", "--server", server_, "--tls-ca", pki_.ca, "--token", kRootToken,
           "town", "--resolution", "0.2", "--labels", "ground", "--json"});
  const ScopedEnv token("SEMMAP_TOKEN", kReaderToken);
  const ScopedEnv ca("SEMMAP_TLS_CA", pki_.ca);
  const ScopedEnv server("SEMMAP_SERVER", server_);
  const json l = RunJson({"maps", "list", "--json"});
  ASSERT_EQ(l["maps"].size(), 1u);
  ExpectFailure({"maps", "delete", "town"}, 8, "PERMISSION_DENIED");
  ExpectFailure({"models", "delete", "no-such-model"}, 8, "PERMISSION_DENIED");
  // --token beats $SEMMAP_TOKEN.
  EXPECT_EQ(RunJson({"maps", "delete", "town", "--token", kRootToken, "--json"})["deleted"],
            "town");
  // A CA file that cannot be read is a usage error, named after where it came from; offline
  // commands never look at it.
  const ScopedEnv bad_ca("SEMMAP_TLS_CA", Path("missing.pem"));
  ExpectFailure({"maps", "list"}, 2, "SEMMAP_TLS_CA: cannot read");
  ExpectFailure({"maps", "list", "--tls-ca", Path("missing2.pem")}, 2, "--tls-ca: cannot read");
  std::ofstream(Path("empty.xyz")) << "0 0 0 0\n1 0 0 0\n";
  EXPECT_EQ(Run({"map", "build", "--out", Path("m.smap"), "--resolution", "0.5", "--labels",
                 "ground", Path("empty.xyz")})
                .exit_code,
            0);
}

TEST_F(CliAuthTest, MutualTlsNeedsTheClientCertificateFlags) {
  StartServer({"--tls-client-ca", pki_.ca});
  ExpectFailure({"maps", "list", "--server", server_, "--tls-ca", pki_.ca, "--token", kRootToken},
                7, "UNAVAILABLE");
  const json l =
      RunJson({"maps", "list", "--server", server_, "--tls-ca", pki_.ca, "--token", kRootToken,
               "--tls-cert", pki_.client_cert, "--tls-key", pki_.client_key, "--json"});
  EXPECT_EQ(l["maps"].size(), 0u);
  ExpectFailure(
      {"maps", "list", "--server", server_, "--tls-ca", pki_.ca, "--tls-cert", pki_.client_cert}, 2,
      "--tls-cert and --tls-key");
}

TEST_F(CliAuthTest, ServeRefusesANonLoopbackAddressWithoutTlsAndTokens) {
  const RunResult r = Run({"serve", "--listen", "0.0.0.0:0", "--data-dir", Path("data"), "--json"});
  EXPECT_EQ(r.exit_code, 2) << r.err;
  EXPECT_EQ(r.out, "");
  EXPECT_NE(r.err.find("is not a loopback address"), std::string::npos) << r.err;
  EXPECT_NE(r.err.find("--insecure"), std::string::npos) << r.err;
}

}  // namespace
