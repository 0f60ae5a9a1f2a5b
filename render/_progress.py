"""Progress of long renders on stderr: chunks done, elapsed and remaining time."""

from __future__ import annotations

import sys
import time

_state = {"start": None, "enabled": False}


def begin(enabled: bool = True) -> None:
    _state["start"] = time.perf_counter()
    _state["enabled"] = enabled
    _state["last"] = -1e9
    _state["done"] = 0


def stop() -> None:
    """No more progress lines (e.g. after Ctrl-C: the computation may still be running
    and calling back)."""
    _state["enabled"] = False


def report(done: int, total: int) -> None:
    """Chunk `done` of `total` finished. With several devices each reports its own
    chunks (the same `total` per device); only progress past the furthest reported
    counts, so lines stay monotone and the last one is printed once."""
    if not _state["enabled"] or done <= _state.get("done", 0):
        return
    _state["done"] = done
    if _state["start"] is None:
        _state["start"] = time.perf_counter()
    elapsed = time.perf_counter() - _state["start"]
    remaining = elapsed / done * (total - done) if done else float("nan")
    tty = sys.stderr.isatty()
    if not tty and done < total and elapsed - _state.get("last", -1e9) < 5.0:
        return  # in logs, one line every 5 s at most
    _state["last"] = elapsed
    end = "\n" if (done >= total or not tty) else ""
    lead = "\r" if tty else ""
    sys.stderr.write(f"{lead}  chunk {done}/{total}  elapsed {elapsed:6.1f} s  remaining {remaining:6.1f} s{end}")
    sys.stderr.flush()
