#include "notify.h"

#include <spdlog/spdlog.h>
#include <systemd/sd-daemon.h>

#include <chrono>
#include <cstdlib>

namespace semmap::server {

ServiceNotifier::ServiceNotifier() {
  const char* socket = std::getenv("NOTIFY_SOCKET");
  active_ = socket != nullptr && socket[0] != '\0';
  if (!active_) return;
  uint64_t usec = 0;
  // > 0: a watchdog for this process (it checks $WATCHDOG_PID against our pid when set).
  if (sd_watchdog_enabled(/*unset_environment=*/0, &usec) > 0) watchdog_usec_ = usec;
}

ServiceNotifier::~ServiceNotifier() { StopWatchdog(); }

void ServiceNotifier::Send(const std::string& message) {
  if (!active_) return;
  const int r = sd_notify(/*unset_environment=*/0, message.c_str());
  // Not fatal: the service manager decides what a missing message means (a start timeout, a
  // watchdog restart); the log says why it came to that.
  if (r < 0) spdlog::warn("sd_notify({}) failed: error {}", message.substr(0, 40), -r);
}

void ServiceNotifier::Status(const std::string& text) { Send("STATUS=" + text); }

void ServiceNotifier::ExtendStartTimeout(double seconds) {
  Send("EXTEND_TIMEOUT_USEC=" + std::to_string(static_cast<uint64_t>(seconds * 1e6)));
}

void ServiceNotifier::Ready(const std::string& status) { Send("READY=1\nSTATUS=" + status); }

void ServiceNotifier::Stopping(const std::string& status) {
  StopWatchdog();
  Send("STOPPING=1\nSTATUS=" + status);
}

void ServiceNotifier::StartWatchdog(std::function<bool()> alive) {
  if (!active_ || watchdog_usec_ == 0 || watchdog_.joinable()) return;
  // Half the interval, as sd_watchdog_enabled(3) advises: one late ping is not yet a restart.
  const auto period = std::chrono::microseconds(watchdog_usec_ / 2);
  watchdog_ = std::thread([this, period, alive = std::move(alive)] {
    std::unique_lock<std::mutex> lock(mu_);
    while (!stop_) {
      lock.unlock();
      const bool ok = alive();
      lock.lock();
      if (stop_) break;  // STOPPING=1 may be on its way: no ping after it
      if (ok) Send("WATCHDOG=1");
      stop_cv_.wait_for(lock, period, [this] { return stop_; });
    }
  });
}

void ServiceNotifier::StopWatchdog() {
  {
    std::lock_guard<std::mutex> lock(mu_);
    stop_ = true;
  }
  stop_cv_.notify_all();
  if (watchdog_.joinable()) watchdog_.join();
}

}  // namespace semmap::server
