// Certificates for the TLS tests, made with the `openssl` command (scripts/install-deps installs
// it) at run time in a test's folder, so none is checked in and none expires in the repository:
// a CA, a server certificate for 127.0.0.1, ::1 and localhost (subjectAltName) signed by it, a
// client certificate signed by it, and a second, unrelated CA with a client certificate of its
// own (one a server trusting only the first CA must refuse). EC P-256 keys: quick to make.
#pragma once

#include <fcntl.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace semmap::testing_util {

struct TestPki {
  std::string ca;  // CA certificate (PEM) that signed the ones below
  std::string server_cert, server_key;
  std::string client_cert, client_key;  // CN robot-7
  std::string other_ca;                 // an unrelated CA
  std::string other_client_cert, other_client_key;
};

inline std::string ReadText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

/// Runs `openssl args...` in `dir`; empty on success, else the command and what it printed.
inline std::string RunOpenssl(const std::string& dir, const std::vector<std::string>& args) {
  std::vector<std::string> argv_s = {"openssl"};
  argv_s.insert(argv_s.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (auto& a : argv_s) argv.push_back(a.data());
  argv.push_back(nullptr);
  const std::string log = dir + "/openssl.log";
  const pid_t pid = fork();
  if (pid == 0) {
    const int fd = open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0600);
    if (fd < 0 || chdir(dir.c_str()) != 0 || dup2(fd, 1) < 0 || dup2(fd, 2) < 0) _exit(126);
    execvp("openssl", argv.data());
    _exit(127);
  }
  int status = 0;
  if (pid < 0 || waitpid(pid, &status, 0) != pid || !WIFEXITED(status) ||
      WEXITSTATUS(status) != 0) {
    std::string cmd;
    for (const auto& a : argv_s) cmd += a + " ";
    const int code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
    return cmd + "failed (exit " + std::to_string(code) +
           (code == 127 ? ": is openssl installed? scripts/install-deps installs it" : "") +
           "): " + ReadText(log);
  }
  return "";
}

/// Makes the certificates in `dir` (an existing folder). Empty on success, else what failed.
inline std::string MakeTestPki(const std::string& dir, TestPki* pki) {
  const std::vector<std::string> kEcKey = {"-newkey", "ec", "-pkeyopt",
                                           "ec_paramgen_curve:prime256v1", "-nodes"};
  auto make_ca = [&](const std::string& name) {
    std::vector<std::string> a = {"req", "-x509"};
    a.insert(a.end(), kEcKey.begin(), kEcKey.end());
    a.insert(a.end(), {"-keyout", name + ".key", "-out", name + ".pem", "-days", "2", "-subj",
                       "/CN=semmap test " + name, "-addext", "basicConstraints=critical,CA:TRUE",
                       "-addext", "keyUsage=critical,keyCertSign,cRLSign"});
    return RunOpenssl(dir, a);
  };
  // A key and a certificate for `name` signed by `ca`, with the extensions `ext`.
  auto make_leaf = [&](const std::string& name, const std::string& cn, const std::string& ca,
                       const std::string& ext, int serial) {
    std::ofstream(dir + "/" + name + ".ext") << ext;
    std::vector<std::string> a = {"req", "-new"};
    a.insert(a.end(), kEcKey.begin(), kEcKey.end());
    a.insert(a.end(), {"-keyout", name + ".key", "-out", name + ".csr", "-subj", "/CN=" + cn});
    std::string err = RunOpenssl(dir, a);
    if (!err.empty()) return err;
    return RunOpenssl(dir, {"x509", "-req", "-in", name + ".csr", "-CA", ca + ".pem", "-CAkey",
                            ca + ".key", "-set_serial", std::to_string(serial), "-days", "2",
                            "-out", name + ".pem", "-extfile", name + ".ext"});
  };
  const std::string server_ext =
      "subjectAltName=IP:127.0.0.1,IP:::1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
      "keyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth\n";
  const std::string client_ext =
      "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
      "extendedKeyUsage=clientAuth\n";
  for (std::string err : {make_ca("ca"), make_leaf("server", "localhost", "ca", server_ext, 2),
                          make_leaf("client", "robot-7", "ca", client_ext, 3), make_ca("other-ca"),
                          make_leaf("other-client", "intruder", "other-ca", client_ext, 4)}) {
    if (!err.empty()) return err;
  }
  for (const char* key :
       {"ca.key", "server.key", "client.key", "other-ca.key", "other-client.key"}) {
    ::chmod((dir + "/" + key).c_str(), 0600);
  }
  pki->ca = dir + "/ca.pem";
  pki->server_cert = dir + "/server.pem";
  pki->server_key = dir + "/server.key";
  pki->client_cert = dir + "/client.pem";
  pki->client_key = dir + "/client.key";
  pki->other_ca = dir + "/other-ca.pem";
  pki->other_client_cert = dir + "/other-client.pem";
  pki->other_client_key = dir + "/other-client.key";
  return "";
}

}  // namespace semmap::testing_util
