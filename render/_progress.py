"""Progress of long renders on stderr: chunks done, elapsed and remaining time."""

from __future__ import annotations

import sys
import time

_state = {"start": None, "enabled": False}


def begin(enabled: bool = True) -> None:
    _state["start"] = time.perf_counter()
    _state["enabled"] = enabled


def report(done: int, total: int) -> None:
    if not _state["enabled"]:
        return
    if _state["start"] is None:
        _state["start"] = time.perf_counter()
    elapsed = time.perf_counter() - _state["start"]
    remaining = elapsed / done * (total - done) if done else float("nan")
    end = "\n" if done >= total else ""
    sys.stderr.write(f"\r  chunk {done}/{total}  elapsed {elapsed:6.1f} s  remaining {remaining:6.1f} s{end}")
    sys.stderr.flush()
