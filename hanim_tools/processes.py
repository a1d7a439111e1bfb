"""Child processes a command starts (hanim-demo's sim and server), stopped cleanly whatever stage of their
start-up they are in."""

from __future__ import annotations

import signal
import subprocess

__all__ = ["stop_processes"]


def stop_processes(procs, timeout: float = 10.0) -> list[int | None]:
    """SIGTERM each running process, wait for all, SIGKILL what does not end; their exit codes.

    SIGTERM, not SIGINT: a command still starting (Python importing its modules) ends silently on
    SIGTERM, where SIGINT raised KeyboardInterrupt in its imports and printed a traceback (18 of 20
    hanim-serves stopped 0-95 ms after they started); once started, each command ends on SIGTERM as on
    Ctrl-C."""
    procs = [p for p in procs if p is not None]
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(timeout=timeout))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
    return codes
