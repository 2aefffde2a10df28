#include "thread_priority.h"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <string>

namespace semmap::server {

namespace {

// setpriority(PRIO_PROCESS, tid) sets one thread's nice value on Linux (POSIX would mean the
// whole process; Linux's threads are its tasks).
id_t ThisThreadsId() { return static_cast<id_t>(syscall(SYS_gettid)); }

}  // namespace

Status LowerThisThreadsPriority(int nice) {
  if (nice < 0 || nice > 19) {
    return Status::InvalidArgument("a nice value to add must be 0..19 (got " +
                                   std::to_string(nice) + ")");
  }
  if (nice == 0) return Status::Ok();
  const int now = ThisThreadsNice();
  const int target = now + nice > 19 ? 19 : now + nice;
  if (setpriority(PRIO_PROCESS, ThisThreadsId(), target) != 0) {
    return Status::IoError(std::string("setpriority: ") + std::strerror(errno));
  }
  return Status::Ok();
}

int ThisThreadsNice() {
  // getpriority may return -1 as a value: errno tells an error apart.
  errno = 0;
  const int n = getpriority(PRIO_PROCESS, ThisThreadsId());
  return errno == 0 ? n : 0;
}

}  // namespace semmap::server
