"""Child processes of the GPU check, in process groups of their own."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from typing import Any

__all__ = ["run_group"]


def run_group(cmd: list[str], timeout: float | None = None, **kw: Any) -> tuple[int | None, str, str]:
    """Run ``cmd`` in a process group of its own and wait; past ``timeout`` kill the whole group.

    A section's children (pytest, the service and its worker, inductor's compile workers) die with
    it, so nothing of a cut-off section holds the GPU while the next one runs. Returns (exit code,
    or None when it was killed; stdout; stderr), the outputs "" unless piped in ``kw``.
    """
    proc = subprocess.Popen(cmd, start_new_session=True, **kw)
    code: int | None
    try:
        out, err = proc.communicate(timeout=timeout)
        code = proc.returncode
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        out, err = proc.communicate()
        code = None
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)  # stragglers of a finished one
    return code, out or "", err or ""
