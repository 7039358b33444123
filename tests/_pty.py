"""Run a command on a pseudo-terminal (as a user's shell would), bounded in time; for the progress tests."""

from __future__ import annotations

import fcntl
import os
import pty
import select
import signal
import struct
import subprocess
import termios
import time
from collections.abc import Sequence


def run_on_pty(cmd: Sequence[str], timeout_s: float, env: dict[str, str] | None = None,
               cwd: str | None = None) -> tuple[int, str]:  # fmt: skip
    """(exit code, everything the command wrote to its terminal) of cmd run with stdin, stdout and stderr on a
    new pseudo-terminal of 24 x 100 characters; killed (and AssertionError) after timeout_s."""
    leader, follower = pty.openpty()
    fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
    proc = subprocess.Popen(list(cmd), stdin=follower, stdout=follower, stderr=follower, env=env, cwd=cwd,
                            start_new_session=True, close_fds=True)  # fmt: skip
    os.close(follower)
    chunks: list[bytes] = []
    end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < end:
            ready, _, _ = select.select([leader], [], [], 0.2)
            if ready:
                try:
                    data = os.read(leader, 65536)
                except OSError:  # the terminal closed: the command ended
                    break
                if not data:
                    break
                chunks.append(data)
            elif proc.poll() is not None:
                break
        else:
            os.killpg(proc.pid, signal.SIGKILL)
            raise AssertionError(f"{cmd} did not finish within {timeout_s} s")
        code = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        os.close(leader)
    return code, b"".join(chunks).decode("utf-8", "replace")
