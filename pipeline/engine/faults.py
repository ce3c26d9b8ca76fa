"""Fault-injection checkpoints for the fault-matrix tests (issue 16).

A job calls :func:`checkpoint` at the start of each phase (``ingest``, ``blocks``,
``planes``, ``outputs``, ``recording``, ``report``). When the environment variable
``URBANMODEL_KILL_AT`` names that phase, the process sends itself ``SIGKILL``,
as a power cut or an out-of-memory kill would: no ``finally`` block, no atexit
handler and no flush runs. Tests use it to show that every phase can be killed
and the job re-run to a complete, identical output. The variable is unset in
normal use, and then a checkpoint costs one dictionary lookup.
"""

from __future__ import annotations

import os
import signal

__all__ = ["KILL_ENV", "PHASES", "checkpoint"]

KILL_ENV = "URBANMODEL_KILL_AT"
PHASES = ("ingest", "occlusion", "blocks", "planes", "outputs", "recording", "report")


def checkpoint(phase: str) -> None:
    """SIGKILL this process when ``URBANMODEL_KILL_AT`` names ``phase``."""
    if phase not in PHASES:  # a typo in the caller must not silently never fire
        raise ValueError(f"unknown phase {phase!r}; valid: {', '.join(PHASES)}")
    want = os.environ.get(KILL_ENV)
    if want and phase in want.split(","):
        os.kill(os.getpid(), signal.SIGKILL)
