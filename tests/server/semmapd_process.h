// The real semmapd binary as a child process, for the tests that kill or load it (crash_test,
// classify_server_test, load_test, reliability_test). The tests define SEMMAPD_PATH as the
// binary's path.
#pragma once

#include <fcntl.h>
#include <grpcpp/grpcpp.h>
#include <signal.h>
#include <sys/prctl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <regex>
#include <sstream>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include "semmap/v1/map_service.grpc.pb.h"

namespace semmap::server::test_client {

namespace v1 = ::semmap::v1;

inline std::string ReadFile(const std::filesystem::path& p) {
  std::ifstream in(p, std::ios::binary);
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

inline std::string Tail(const std::string& s, size_t n = 3000) {
  return s.size() <= n ? s : "..." + s.substr(s.size() - n);
}

// One semmapd process: stdout and stderr go to a log file, the bound port is read from its
// "listening on port N" line (and with --http-listen the viewer's from "http listening on port N").
class Semmapd {
 public:
  Semmapd(std::string data_dir, std::filesystem::path log, std::vector<std::string> flags)
      : data_dir_(std::move(data_dir)), log_(std::move(log)), flags_(std::move(flags)) {}
  ~Semmapd() {
    if (pid_ > 0) {
      ::kill(pid_, SIGKILL);
      ::waitpid(pid_, nullptr, 0);
    }
  }

  // Environment variables of the next Start ("NAME=VALUE"), replacing the test's own of the same
  // names.
  void SetEnvironment(std::vector<std::string> env) { env_ = std::move(env); }

  // Spawns the server and waits until it serves. Empty on success, else what went wrong.
  std::string Start() {
    std::vector<std::string> args = {SEMMAPD_PATH, "--listen", "127.0.0.1:0", "--data-dir",
                                     data_dir_};
    args.insert(args.end(), flags_.begin(), flags_.end());
    std::vector<char*> argv;
    for (auto& a : args) argv.push_back(a.data());
    argv.push_back(nullptr);
    std::vector<char*> envp;
    for (char** e = environ; *e != nullptr; ++e) {
      const std::string_view entry(*e);
      bool replaced = false;
      for (const std::string& own : env_) {
        const std::string_view name = std::string_view(own).substr(0, own.find('=') + 1);
        replaced = replaced || entry.substr(0, name.size()) == name;
      }
      if (!replaced) envp.push_back(*e);
    }
    for (auto& e : env_) envp.push_back(e.data());
    envp.push_back(nullptr);
    const int log_fd = ::open(log_.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
    if (log_fd < 0) return "cannot create " + log_.string();
    const pid_t parent = ::getpid();
    pid_ = ::fork();
    if (pid_ == 0) {
      // Only async-signal-safe calls until exec. The server dies with the test.
      ::prctl(PR_SET_PDEATHSIG, SIGKILL);
      if (::getppid() != parent) ::_exit(127);
      ::dup2(log_fd, 1);
      ::dup2(log_fd, 2);
      ::execve(argv[0], argv.data(), envp.data());
      ::_exit(127);
    }
    ::close(log_fd);
    if (pid_ < 0) return "fork failed: " + std::string(strerror(errno));
    const std::regex port_re("(^|\n)listening on port ([0-9]+)");
    const std::regex http_re("http listening on port ([0-9]+)");
    const bool wants_http =
        std::find(flags_.begin(), flags_.end(), "--http-listen") != flags_.end();
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
    while (std::chrono::steady_clock::now() < deadline) {
      std::smatch m;
      const std::string log = ReadFile(log_);
      std::smatch h;
      if (std::regex_search(log, m, port_re) &&
          (!wants_http || std::regex_search(log, h, http_re))) {
        port_ = std::stoi(m[2]);
        if (wants_http) http_port_ = std::stoi(h[1]);
        channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(port_),
                                       grpc::InsecureChannelCredentials());
        stub_ = v1::MapService::NewStub(channel_);
        return "";
      }
      int status = 0;
      if (::waitpid(pid_, &status, WNOHANG) == pid_) {
        pid_ = -1;
        return "semmapd exited before serving (status " + std::to_string(status) + "):\n" + log;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(10));
    }
    return "semmapd did not announce its port within 120 s:\n" + Tail(ReadFile(log_));
  }

  void Signal(int sig) const { ::kill(pid_, sig); }
  // Waits for the process; its wait status.
  int Wait() {
    int status = 0;
    ::waitpid(pid_, &status, 0);
    pid_ = -1;
    return status;
  }
  pid_t pid() const { return pid_; }
  int port() const { return port_; }
  int http_port() const { return http_port_; }
  v1::MapService::Stub* stub() const { return stub_.get(); }
  std::shared_ptr<grpc::Channel> channel() const { return channel_; }
  std::string log() const { return ReadFile(log_); }

 private:
  std::string data_dir_;
  std::filesystem::path log_;
  std::vector<std::string> flags_;
  std::vector<std::string> env_;
  pid_t pid_ = -1;
  int port_ = 0;
  int http_port_ = 0;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::MapService::Stub> stub_;
};

/// GetMap of a server process, with a deadline (a test of a process never waits forever).
inline grpc::Status GetMap(v1::MapService::Stub* stub, const std::string& name, v1::MapInfo* info) {
  v1::GetMapRequest req;
  req.set_name(name);
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(30));
  return stub->GetMap(&ctx, req, info);
}

}  // namespace semmap::server::test_client
