"""Runs the real semmapd binary on a free loopback port with a temporary data folder."""

import os
import re
import shutil
import signal
import subprocess
import tempfile
import time


def semmapd_path() -> str:
    path = os.environ.get("SEMMAPD", "")
    if not path or not os.access(path, os.X_OK):
        raise RuntimeError(f"set SEMMAPD to the semmapd binary (got {path!r})")
    return path


class ServerProcess:
    """semmapd --listen 127.0.0.1:0 --data-dir <tmp>; port parsed from its 'listening on port'.

    ``data_dir`` may be given to restart on an existing store; otherwise a temporary one is made
    and removed by ``cleanup()``.
    """

    def __init__(self, *extra_flags: str, data_dir: str = None):
        self._own_dir = data_dir is None
        self.data_dir = data_dir or tempfile.mkdtemp(prefix="semmapd-py-")
        self.extra_flags = list(extra_flags)
        self.proc = None
        self.port = None
        self.log_path = None

    def start(self, timeout_s: float = 30.0) -> "ServerProcess":
        fd, self.log_path = tempfile.mkstemp(prefix="semmapd-log-", suffix=".txt")
        with os.fdopen(fd, "wb") as log:
            self.proc = subprocess.Popen(
                [semmapd_path(), "--listen", "127.0.0.1:0", "--data-dir",
                 os.path.join(self.data_dir, "store"), *self.extra_flags],
                stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = re.search(r"listening on port (\d+)", self.log())
            if m:
                self.port = int(m.group(1))
                return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"semmapd exited with {self.proc.returncode}:\n{self.log()}")
            time.sleep(0.02)
        self.proc.kill()
        raise RuntimeError(f"semmapd did not report its port in {timeout_s} s:\n{self.log()}")

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def log(self) -> str:
        with open(self.log_path, "rb") as f:
            return f.read().decode("utf-8", "replace")

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM, then waits; returns the exit code (kills and raises if it hangs)."""
        if self.proc is None or self.proc.poll() is not None:
            return self.proc.returncode if self.proc else 0
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise RuntimeError(f"semmapd ignored SIGTERM for {timeout_s} s:\n{self.log()}")

    def cleanup(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.log_path and os.path.exists(self.log_path):
            os.remove(self.log_path)
        if self._own_dir:
            shutil.rmtree(self.data_dir, ignore_errors=True)
