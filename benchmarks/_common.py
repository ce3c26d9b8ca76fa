"""Helpers the benchmark scripts share: the code version a measurement was made with."""

from __future__ import annotations

import hashlib
import subprocess
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def git(*args: str) -> str:
    """``git -C ROOT ARGS`` stdout, stripped ("" without git)."""
    try:
        r = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
    except OSError:
        return ""
    return r.stdout.strip()


def code_version(files: Sequence[str] = ()) -> dict[str, Any]:
    """Commit, uncommitted files and the sha256 (12 hex) of the ``files`` measured."""
    return {
        "commit": git("log", "-1", "--format=%h"),
        # porcelain lines are "XY path"; git() strips the output, so the first line may
        # have lost its leading blank (" M path" -> "M path"): split on the first blank
        "dirty_files": [
            ln.strip().split(" ", 1)[-1].strip()
            for ln in git("status", "--porcelain").splitlines()
        ],
        "sha256_12": {
            f: hashlib.sha256((ROOT / f).read_bytes()).hexdigest()[:12]
            for f in files
            if (ROOT / f).is_file()
        },
    }
