"""Rendering with JAX's distributed runtime: one image over the devices of several
processes (hosts), written once.

Every process runs the same program: it joins the runtime (`initialize`), loads the same
scene, and calls ``render.render(scene, devices=None)``. ``jax.devices()`` then lists the
devices of every process; the pixels are split into one contiguous block per device, and
each device traces its block (random numbers depend only on the pixel and sample index,
so the image is the one a single process renders, bit for bit). The image comes back as a
global array spread over the processes; `gather` collects it on every process, and the
main process (`is_main`) writes it.
"""

from __future__ import annotations

import os
import re

__all__ = ["DistributedError", "check_address", "gather", "initialize", "is_main", "process_count", "process_index"]


class DistributedError(ValueError):
    """The distributed runtime could not be joined; the message says what to change."""


_ADDRESS = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[^\s:\[\]]+):(?P<port>[0-9]{1,5})$")


def check_address(coordinator: str) -> None:
    """Raise `DistributedError` unless `coordinator` is ``HOST:PORT`` (plain Python, no JAX)."""
    m = _ADDRESS.match(coordinator) if isinstance(coordinator, str) else None
    if m is None or not 1 <= int(m.group("port")) <= 65535:
        raise DistributedError(
            f"coordinator must be HOST:PORT (process 0's address and a free port, e.g. "
            f"node001:12345), got {coordinator!r}")


def _split(coordinator: str) -> tuple[str, int]:
    host, _, port = coordinator.rpartition(":")
    return host.strip("[]"), int(port)


def _check_coordinator(coordinator: str, process_id: int, timeout_s: float) -> None:
    """Refuse, with a message, what would otherwise end the process inside XLA (which
    aborts when the coordinator cannot be reached): process 0 needs the port free, the
    others need process 0 listening there within `timeout_s`."""
    import socket
    import time

    host, port = _split(coordinator)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as e:
        raise DistributedError(f"coordinator {coordinator}: cannot resolve host {host!r} ({e.strerror})") from None
    if process_id == 0:
        with socket.socket(socket.AF_INET6 if infos[0][0] == socket.AF_INET6 else socket.AF_INET) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(("", port))
            except OSError as e:
                raise DistributedError(
                    f"coordinator {coordinator}: process 0 cannot listen on port {port} ({e.strerror}); "
                    f"choose a free port") from None
        return
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=min(5.0, max(0.1, timeout_s))):
                return
        except OSError as e:
            if time.monotonic() >= deadline:
                raise DistributedError(
                    f"coordinator {coordinator}: nothing listens there after {timeout_s:g} s ({e.strerror or e}); "
                    f"start process 0 with the same coordinator address, and check host and port") from None
            time.sleep(0.2)


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None,
               *, cpu_devices: int | None = None, timeout_s: int = 300) -> tuple[int, int]:
    """Join JAX's distributed runtime; returns ``(process_index, process_count)``.

    Call it in every process before anything else uses JAX (before the first render, scene
    load with arrays, or `jax.devices()`). ``coordinator`` is ``HOST:PORT`` of process 0
    (which starts the coordinator service there), ``num_processes`` the number of
    processes and ``process_id`` this one's index, 0 to num_processes - 1 (the coordinator
    may come from ``JAX_COORDINATOR_ADDRESS`` instead). All three None: read from the
    cluster's environment as `jax.distributed.initialize` does (SLURM, Open MPI, TPU
    pods); ``num_processes=1`` with no coordinator is a plain single process.

    ``cpu_devices``: on a CPU, how many host devices this process shows (one per core it
    may use; JAX's default is one). GPUs: every local GPU, or under SLURM one per task.

    Raises `DistributedError` for a malformed address, inconsistent counts, JAX already
    started in this process, a port process 0 cannot listen on, or (other processes) no
    coordinator listening within ``timeout_s``. A process that never joins is JAX's to
    report: the others end after ``timeout_s`` with the runtime's own fatal error.
    """
    if coordinator is None and num_processes is not None:
        coordinator = os.environ.get("JAX_COORDINATOR_ADDRESS") or None
    given = [v is not None for v in (coordinator, num_processes, process_id)]
    if num_processes is not None:
        if not isinstance(num_processes, int) or isinstance(num_processes, bool) or num_processes < 1:
            raise DistributedError(f"num_processes must be an integer >= 1, got {num_processes!r}")
    if process_id is not None:
        if not isinstance(process_id, int) or isinstance(process_id, bool) or process_id < 0:
            raise DistributedError(f"process_id must be an integer >= 0, got {process_id!r}")
        if num_processes is not None and process_id >= num_processes:
            raise DistributedError(
                f"process_id must be below num_processes ({num_processes}): processes are numbered "
                f"0 to {num_processes - 1}, got {process_id}")
    if cpu_devices is not None and (not isinstance(cpu_devices, int) or isinstance(cpu_devices, bool) or cpu_devices < 1):
        raise DistributedError(f"cpu_devices must be an integer >= 1, got {cpu_devices!r}")
    if coordinator is not None:
        check_address(coordinator)

    if num_processes == 1 and coordinator is None and process_id in (None, 0) and cpu_devices is None:
        return 0, 1  # one process: nothing to join
    if any(given) and num_processes != 1 and not all(given):
        missing = [n for n, g in zip(("coordinator", "num_processes", "process_id"), given) if not g]
        raise DistributedError(
            f"give coordinator, num_processes and process_id together (or none of them, to read "
            f"the cluster's environment); missing: {', '.join(missing)}")
    if coordinator is not None and process_id is not None:
        _check_coordinator(coordinator, process_id, timeout_s)
    import jax
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise DistributedError(
            "JAX has already started in this process (a computation, a scene loaded, or jax.devices() "
            "ran before): call render.distributed.initialize first")
    if cpu_devices is not None:
        jax.config.update("jax_num_cpu_devices", cpu_devices)
    if num_processes == 1 and coordinator is None:
        return 0, 1
    try:
        jax.distributed.initialize(coordinator, num_processes, process_id, initialization_timeout=int(timeout_s))
    except ValueError as e:  # no cluster environment found, or values JAX refuses
        raise DistributedError(
            f"cannot join the distributed runtime: {e}. Outside a cluster that JAX detects "
            f"(SLURM, Open MPI), give coordinator HOST:PORT, num_processes and process_id") from None
    except RuntimeError as e:
        raise DistributedError(f"cannot join the distributed runtime: {str(e).strip().splitlines()[0]}") from None
    except Exception as e:  # XLA's own errors (a coordinator that is not reachable in time)
        if type(e).__name__ not in ("XlaRuntimeError", "JaxRuntimeError"):
            raise
        where = coordinator or os.environ.get("JAX_COORDINATOR_ADDRESS", "the cluster's coordinator")
        raise DistributedError(
            f"cannot join the distributed runtime at {where} within {timeout_s} s "
            f"({str(e).strip().splitlines()[0]}): is process 0 running, and the port free and reachable?") from None
    return jax.process_index(), jax.process_count()


def process_index() -> int:
    """This process's index (0 on a single process)."""
    import jax

    return jax.process_index()


def process_count() -> int:
    """The number of processes in the runtime (1 without `initialize`)."""
    import jax

    return jax.process_count()


def is_main() -> bool:
    """Whether this is process 0, the one that writes images and prints."""
    return process_index() == 0


def gather(tree):
    """The full image (or dict of images) as numpy arrays on every process.

    A render over the devices of several processes returns a global array of which each
    process holds its own blocks; this collects them (``process_allgather``, a collective:
    every process must call it). On one process it is ``np.asarray``.
    """
    import jax
    import numpy as np

    if jax.process_count() == 1:
        return jax.tree_util.tree_map(np.asarray, tree)
    from jax.experimental import multihost_utils

    return jax.tree_util.tree_map(
        lambda x: np.asarray(x) if getattr(x, "is_fully_addressable", True) else np.asarray(
            multihost_utils.process_allgather(x, tiled=True)), tree)
