// Running the semmap binary (SEMMAP_CLI) from the CLI's end-to-end tests.
#pragma once

#include <fcntl.h>
#include <sys/wait.h>
#include <unistd.h>

#include <cerrno>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#ifndef SEMMAP_CLI
#error "SEMMAP_CLI must be the path of the semmap binary"
#endif

namespace semmap::cli_testing {

struct RunResult {
  int exit_code = -1;
  std::string out, err;
};

inline std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

/// Starts `SEMMAP_CLI args...` in `cwd` with stdout and stderr going to files (so neither pipe
/// can fill up and block the child); returns the pid, or -1 when fork fails.
inline pid_t Spawn(const std::vector<std::string>& args, const std::string& cwd,
                   const std::string& out_path, const std::string& err_path) {
  std::vector<std::string> argv_s = {SEMMAP_CLI};
  argv_s.insert(argv_s.end(), args.begin(), args.end());
  std::vector<char*> argv;
  for (auto& a : argv_s) argv.push_back(a.data());
  argv.push_back(nullptr);
  const pid_t pid = fork();
  if (pid == 0) {
    const int out = open(out_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    const int err = open(err_path.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (out < 0 || err < 0 || chdir(cwd.c_str()) != 0 || dup2(out, STDOUT_FILENO) < 0 ||
        dup2(err, STDERR_FILENO) < 0) {
      _exit(126);
    }
    execv(argv[0], argv.data());
    _exit(127);
  }
  return pid;
}

/// The exit code of `pid` (128 + signal when killed), -1 when it cannot be waited for.
inline int WaitExit(pid_t pid) {
  if (pid < 0) return -1;
  int status = 0;
  while (waitpid(pid, &status, 0) < 0) {
    if (errno != EINTR) return -1;
  }
  if (WIFEXITED(status)) return WEXITSTATUS(status);
  if (WIFSIGNALED(status)) return 128 + WTERMSIG(status);
  return -1;
}

/// Runs `semmap args...` in `dir` to completion; stdout and stderr are read back from
/// `dir/.stdout` and `dir/.stderr`.
inline RunResult RunCli(const std::vector<std::string>& args, const std::string& dir) {
  const std::string out_path = dir + "/.stdout", err_path = dir + "/.stderr";
  RunResult r;
  r.exit_code = WaitExit(Spawn(args, dir, out_path, err_path));
  r.out = ReadAll(out_path);
  r.err = ReadAll(err_path);
  return r;
}

}  // namespace semmap::cli_testing
