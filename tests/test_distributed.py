"""Two processes on this machine, joined by JAX's distributed runtime (CPU collectives,
gloo), render one image over both processes' devices: it equals the single-process
render bit for bit (random numbers depend only on the pixel and sample index)."""

from __future__ import annotations

import importlib.util
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

import render

HERE = os.path.dirname(os.path.abspath(__file__))
WORKER = os.path.join(HERE, "_distributed_worker.py")


def _worker_module():
    spec = importlib.util.spec_from_file_location("_distributed_worker", WORKER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_processes(n: int, out: str, *extra: str, timeout: float = 600) -> None:
    """Start `n` worker processes on localhost and wait for all of them; fail with their
    output if any fails or they do not finish in `timeout` seconds."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([os.path.join(HERE, ".."), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("XLA_FLAGS", None)  # one host device per process (the worker asks for it)
    coordinator = f"127.0.0.1:{_free_port()}"
    procs = [subprocess.Popen([sys.executable, WORKER, coordinator, str(n), str(i), out, *extra], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(n)]
    outputs = []
    try:
        for p in procs:
            outputs.append(p.communicate(timeout=timeout)[0])
    except subprocess.TimeoutExpired:
        for p in procs:
            p.kill()
        pytest.fail(f"distributed workers did not finish in {timeout} s")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    codes = [p.returncode for p in procs]
    assert codes == [0] * n, "\n\n".join(f"process {i} (exit {c}):\n{o[-3000:]}" for i, (c, o) in enumerate(zip(codes, outputs)))


def check_two_processes(tmp_path, names):
    """Render the worker's scenes `names` on two processes and here on one: bit for bit."""
    import threading

    out = str(tmp_path / "two.npz")
    extra = ["--scenes", ",".join(names)] + (["--x64"] if jax.config.jax_enable_x64 else [])
    errors = []

    def go():
        try:
            run_processes(2, out, *extra)
        except BaseException as e:  # noqa: BLE001 - re-raised below
            errors.append(e)

    # the workers compile while this process renders the reference
    t = threading.Thread(target=go)
    t.start()
    scenes = _worker_module().scenes()
    reference = {name: np.asarray(render.render(scenes[name], devices=1)) for name in names}
    t.join()
    if errors:
        raise errors[0]
    got = np.load(out)
    assert int(got["processes"]) == 2 and int(got["devices"]) == 2
    for name, ref in reference.items():
        img = got[name]
        assert img.shape == ref.shape and img.dtype == ref.dtype
        assert np.all(np.isfinite(ref)) and ref.mean() > 1e-3, f"{name}: a black reference proves nothing"
        np.testing.assert_array_equal(img, ref, err_msg=f"{name}: two processes differ from one")


def test_two_processes_render_glass_bit_for_bit(tmp_path):
    check_two_processes(tmp_path, ["glass_sphere"])


@pytest.mark.slow  # three compilations of a translucent scene (~1 min on 2 loaded cores)
def test_two_processes_render_milk_bit_for_bit(tmp_path):
    check_two_processes(tmp_path, ["milk_sphere"])


# -- initialize's errors (no second process needed) ---------------------------------------------
@pytest.mark.parametrize("kwargs, match", [
    (dict(coordinator="node001", num_processes=2, process_id=0), "HOST:PORT"),
    (dict(coordinator="node001:99999", num_processes=2, process_id=0), "HOST:PORT"),
    (dict(coordinator="node001:1234", num_processes=2, process_id=2), "processes are numbered 0 to 1"),
    (dict(coordinator="node001:1234", num_processes=0, process_id=0), "num_processes must be an integer >= 1"),
    (dict(coordinator="node001:1234", num_processes=2), "missing: process_id"),
    (dict(num_processes=2, process_id=1), "missing: coordinator"),
    (dict(coordinator="node001:1234", num_processes=2, process_id=0, cpu_devices=0), "cpu_devices"),
])
def test_initialize_refuses_bad_arguments(kwargs, match):
    jax.devices()  # whatever the order, the argument is what is refused
    with pytest.raises(render.distributed.DistributedError, match=match):
        render.distributed.initialize(**kwargs)


def test_initialize_after_jax_started_says_so():
    jax.devices()
    with pytest.raises(render.distributed.DistributedError, match="already started"):
        render.distributed.initialize("127.0.0.1:1234", 2, 0)
    assert render.distributed.initialize(num_processes=1) == (0, 1)  # one process: nothing to join
    assert render.distributed.is_main() and render.distributed.process_count() == 1


def test_gather_on_one_process_is_numpy():
    x = jax.numpy.arange(6.0).reshape(2, 3)
    out = render.distributed.gather({"a": x, "b": [x]})
    assert isinstance(out["a"], np.ndarray) and isinstance(out["b"][0], np.ndarray)
    np.testing.assert_array_equal(out["a"], np.arange(6.0).reshape(2, 3))
