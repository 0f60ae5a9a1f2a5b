"""The command line under signals: Ctrl-C (SIGINT) during a render and a closed stdout
(SIGPIPE / BrokenPipeError), run as real subprocesses of `python -m glassmilk` (the
`glassmilk` console script's module).

SIGINT and XLA: Python runs its signal handlers only in the main thread between
bytecodes, and the main thread is inside XLA (compiling, or waiting for the compiled
render) for nearly the whole run, so the KeyboardInterrupt is raised when that call
returns, not when the signal arrives. What these tests pin down is that it is handled
then: status 130, one line on stderr, and no output written (or an existing one left as
it was) even though the render finished in the meantime. An interrupt that lands inside
the write itself is covered in-process below (the temp file is removed, the target is
untouched).
"""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from glassmilk.__main__ import main
from render import _image_io

HERE = os.path.dirname(__file__)
GLASS = os.path.abspath(os.path.join(HERE, "..", "examples", "scenes", "glass_sphere.toml"))

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "glassmilk", *args]


def _tiny_scene(tmp_path) -> str:
    """glass_sphere at 8x6: compiles in a few seconds, renders at once."""
    with open(GLASS) as f:
        text = f.read()
    text = text.replace("width = 256", "width = 8").replace("height = 192", "height = 6")
    assert "width = 8" in text and "height = 6" in text
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    return str(path)


def _leftovers(directory) -> list[str]:
    return [p for p in os.listdir(directory) if ".tmp-" in p]


def _env(buffered: bool = False) -> dict:
    env = dict(os.environ)
    env.pop("PYTHONUNBUFFERED", None)
    if not buffered:
        env["PYTHONUNBUFFERED"] = "1"  # a closed pipe fails at the print itself
    return env


@contextlib.contextmanager
def _sigint_not_ignored():
    """The child starts as a command typed at a shell, with SIGINT at its default. A test
    run started in the background by a shell without job control has SIGINT ignored,
    which a child inherits (it would render on). A handled signal is reset to its default
    in the child by exec, so while the child starts this process handles SIGINT. (Not a
    `preexec_fn`: forking a process that runs JAX warns, and warnings are errors here.)"""
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _interrupt_when(out, needle: str, timeout: float = 120.0):
    """Start `glassmilk render GLASS -o out` (64 spp in chunks of 16384 rays, rendered in
    32 blocks: seconds of rendering after the first), wait for a stderr line containing `needle`,
    send SIGINT, and return (status, stdout, stderr)."""
    cmd = _cli("render", GLASS, "-o", str(out), "--spp", "64", "--chunk-size", "16384")
    with _sigint_not_ignored():
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    with proc:
        lines: list[str] = []
        found: list[str] = []
        seen = threading.Event()

        def read_stderr():
            for line in proc.stderr:
                lines.append(line)
                if needle in line and not found:
                    found.append(line)
                    seen.set()
            seen.set()  # EOF: the process ended before the line came

        reader = threading.Thread(target=read_stderr, daemon=True)
        reader.start()
        try:
            if not seen.wait(timeout) or not found:
                pytest.fail(f"no {needle!r} line within {timeout} s; stderr so far:\n{''.join(lines)}")
            proc.send_signal(signal.SIGINT)
            stdout = proc.stdout.read()
            proc.wait(timeout)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            reader.join(10)
    return proc.returncode, stdout, "".join(lines)


def _assert_interrupted(rc, stdout, stderr):
    assert rc == 130, f"status {rc}; stderr:\n{stderr}"
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    messages = [line for line in stderr.splitlines() if "interrupted" in line]
    assert messages == ["glassmilk render: interrupted"], stderr
    assert stderr.splitlines()[-1] == "glassmilk render: interrupted", stderr
    assert "wrote" not in stdout, stdout


@pytest.mark.parametrize("stage, needle", [
    ("rendering", "block "),  # the first progress line: the compiled render is running
    ("tracing", "spp 64"),  # the header line, printed just before the render is traced
])                            # (Python: the KeyboardInterrupt comes at once) and compiled
def test_sigint_exits_130_and_writes_nothing(tmp_path, stage, needle):
    out = tmp_path / "glass.png"
    rc, stdout, stderr = _interrupt_when(out, needle)
    _assert_interrupted(rc, stdout, stderr)
    assert not out.exists()
    assert not _leftovers(tmp_path), os.listdir(tmp_path)


def test_sigint_leaves_an_existing_output_untouched(tmp_path):
    out = tmp_path / "glass.exr"
    old = b"an older render, byte for byte\n" * 100
    out.write_bytes(old)
    mtime = out.stat().st_mtime_ns
    rc, stdout, stderr = _interrupt_when(out, "block ")
    _assert_interrupted(rc, stdout, stderr)
    assert out.read_bytes() == old and out.stat().st_mtime_ns == mtime
    assert os.listdir(tmp_path) == ["glass.exr"]


def test_interrupt_inside_the_write_removes_the_temp_file(tmp_path, capsys, monkeypatch):
    """Ctrl-C while OpenImageIO is writing (the KeyboardInterrupt comes when its call
    returns): the half-written temp file goes, the old image stays, status 130."""
    scene = _tiny_scene(tmp_path)
    out = tmp_path / "tiny.png"
    old = b"previous image bytes"
    out.write_bytes(old)
    calls = []

    def half_write(tmp, spec, pixels):
        calls.append(tmp)
        with open(tmp, "wb") as f:
            f.write(b"\x89PNG truncated")
        raise KeyboardInterrupt

    monkeypatch.setattr(_image_io, "_write_oiio", half_write)
    assert main(["render", scene, "-o", str(out), "-q", "--spp", "1"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "glassmilk render: interrupted" and "Traceback" not in err
    assert calls and os.path.dirname(calls[0]) == str(tmp_path)  # the temp file was next to the target
    assert out.read_bytes() == old
    assert sorted(os.listdir(tmp_path)) == ["tiny.png", "tiny.toml"]


class _SwallowsCtrlC:
    """Ctrl-C arriving while Python runs a finaliser (as in JAX's garbage-collection
    callback during tracing, once seen in the test run): the KeyboardInterrupt is raised
    inside it, and Python ignores it (printing it with a traceback)."""

    def __del__(self):
        signal.raise_signal(signal.SIGINT)


def test_an_interrupt_that_python_swallows_still_stops_the_command(tmp_path, capsys, monkeypatch):
    """The swallowed Ctrl-C during the render: the command still exits 130 with its one
    line, prints no traceback and writes nothing (it is checked before the write)."""
    import render

    scene = _tiny_scene(tmp_path)
    out = tmp_path / "tiny.png"
    run = render.BlockRender.run

    def run_after_a_swallowed_interrupt(self, *a, **k):
        _SwallowsCtrlC()  # dropped at once: its finaliser runs here
        return run(self, *a, **k)

    monkeypatch.setattr(render.BlockRender, "run", run_after_a_swallowed_interrupt)
    with _sigint_not_ignored():
        assert main(["render", scene, "-o", str(out), "-q", "--spp", "1"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "glassmilk render: interrupted", err
    assert not out.exists() and sorted(os.listdir(tmp_path)) == ["tiny.toml"]


def test_interrupt_inside_a_callback_from_c_code_is_an_interrupt(tmp_path, capsys, monkeypatch):
    """Ctrl-C that lands in Python code called from C (NumPy asking a JAX type for its
    dtype, once seen in CI) surfaces as C's SystemError with the KeyboardInterrupt as its
    cause: still status 130 and one line, no "internal error"; the old image stays."""
    scene = _tiny_scene(tmp_path)
    out = tmp_path / "tiny.png"
    out.write_bytes(b"previous image bytes")

    def interrupted_in_c(tmp, spec, pixels):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise SystemError("<function _ScalarMeta.__numpy_dtype__> returned a result with an exception set") from e

    monkeypatch.setattr(_image_io, "_write_oiio", interrupted_in_c)
    assert main(["render", scene, "-o", str(out), "-q", "--spp", "1"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "glassmilk render: interrupted", err
    assert out.read_bytes() == b"previous image bytes"
    assert sorted(os.listdir(tmp_path)) == ["tiny.png", "tiny.toml"]


def test_an_internal_error_without_an_interrupt_is_still_one(tmp_path, capsys, monkeypatch):
    def broken(tmp, spec, pixels):
        try:
            raise KeyError("x")
        except KeyError as e:
            raise SystemError("returned a result with an exception set") from e

    monkeypatch.setattr(_image_io, "_write_oiio", broken)
    assert main(["render", _tiny_scene(tmp_path), "-o", str(tmp_path / "t.png"), "-q", "--spp", "1"]) == 1
    assert "internal error: SystemError" in capsys.readouterr().err


def _closed_stdout(cmd, buffered: bool, timeout: float = 120.0):
    """Run cmd with stdout a pipe whose read end is closed at once (`cmd | head -c 0`):
    the child's first write to stdout, or its flush, gets EPIPE. (status, stderr)."""
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_env(buffered)) as proc:
        proc.stdout.close()
        try:
            _, err = proc.communicate(timeout=timeout)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return proc.returncode, err.decode()


def _assert_quiet(err):
    for needle in ("Traceback", "BrokenPipeError", "Exception ignored", "internal error"):
        assert needle not in err, err


@pytest.mark.parametrize("buffered", [False, True], ids=["unbuffered", "buffered"])
def test_closed_stdout_is_quiet_and_exits_141(tmp_path, buffered):
    """`glassmilk render ... | head -c 0`: the reader is gone before "wrote ..." is printed."""
    scene = _tiny_scene(tmp_path)
    out = tmp_path / "tiny.png"
    rc, err = _closed_stdout(_cli("render", scene, "-o", str(out), "-q", "--spp", "1"), buffered)
    _assert_quiet(err)
    assert err == "", err
    assert rc == 141, f"status {rc}; stderr:\n{err}"
    assert out.exists()  # the image was written before the message that failed
    assert not _leftovers(tmp_path)


@pytest.mark.parametrize("buffered", [False, True], ids=["unbuffered", "buffered"])
def test_closed_stdout_during_help_is_quiet(buffered):
    """argparse prints --help before any subcommand runs: quiet too. (Unbuffered, argparse
    itself swallows the failed write and exits 0; buffered, the flush fails: 141.)"""
    rc, err = _closed_stdout(_cli("render", "--help"), buffered, timeout=60)
    _assert_quiet(err)
    assert rc == (141 if buffered else 0), f"status {rc}; stderr:\n{err}"


@pytest.mark.parametrize("status", [0, 2, 1])
def test_console_script_without_teardown_flushes_and_keeps_the_status(status):
    """Once JAX has started, `entry` ends the process with os._exit (no interpreter
    teardown): what was printed to a pipe still arrives, and the status is the command's."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    code = ("import sys, jax, glassmilk.__main__ as m\n"
            f"m.main = lambda: (print('out line'), print('err line', file=sys.stderr), {status})[-1]\n"
            "assert m._no_teardown_needed()\n"
            "m.entry()\n"
            "print('not reached')\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": root})
    assert r.returncode == status, r.stderr
    assert r.stdout == "out line\n" and r.stderr.strip().endswith("err line"), (r.stdout, r.stderr)
