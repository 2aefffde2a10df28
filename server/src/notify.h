// The process's conversation with systemd's service manager (sd_notify(3), the Type=notify
// protocol), for RunServerUntilSignal: READY=1, STATUS=, WATCHDOG=1 and STOPPING=1 datagrams on
// $NOTIFY_SOCKET. Part of semmap_server_flags, the process part of the server, so that the
// library the tests link in-process (semmap_server) neither links libsystemd nor writes to a
// socket it inherited from the environment.
#pragma once

#include <condition_variable>
#include <cstdint>
#include <functional>
#include <mutex>
#include <string>
#include <thread>

namespace semmap::server {

/// Sends the service manager's messages; every call does nothing when $NOTIFY_SOCKET is unset
/// (a shell, a container, a test). Thread-safe.
class ServiceNotifier {
 public:
  /// Reads $NOTIFY_SOCKET and the watchdog's interval ($WATCHDOG_USEC, for this process when
  /// $WATCHDOG_PID is set) once.
  ServiceNotifier();
  /// Stops the watchdog thread.
  ~ServiceNotifier();
  ServiceNotifier(const ServiceNotifier&) = delete;
  ServiceNotifier& operator=(const ServiceNotifier&) = delete;

  /// Whether there is a service manager to talk to.
  bool active() const { return active_; }
  /// The watchdog's interval in microseconds; 0 when the manager wants no pings.
  uint64_t watchdog_usec() const { return watchdog_usec_; }

  /// STATUS=`text`: one line that `systemctl status` shows.
  void Status(const std::string& text);
  /// EXTEND_TIMEOUT_USEC: the start may take `seconds` more from now (while it makes progress).
  void ExtendStartTimeout(double seconds);
  /// READY=1 and STATUS=`status`.
  void Ready(const std::string& status);
  /// STOPPING=1 and STATUS=`status`. Stops the watchdog first, so that no ping follows it.
  void Stopping(const std::string& status);

  /// With a watchdog interval: a thread calls `alive` every half interval and sends WATCHDOG=1
  /// each time it returns true (a call that blocks or returns false sends nothing, and the
  /// manager restarts the service once the interval passes without a ping). `alive` may send
  /// STATUS= lines itself. Nothing without an interval. Called at most once.
  void StartWatchdog(std::function<bool()> alive);
  /// Joins the watchdog thread (waiting for an `alive` call in progress). Idempotent.
  void StopWatchdog();

 private:
  void Send(const std::string& message);

  bool active_ = false;
  uint64_t watchdog_usec_ = 0;
  std::mutex mu_;  // stop_
  std::condition_variable stop_cv_;
  bool stop_ = false;
  std::thread watchdog_;
};

}  // namespace semmap::server
