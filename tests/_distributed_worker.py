"""One process of a distributed render, started by tests/test_distributed.py (and
benchmarks/distributed.py): joins the runtime, renders the scenes of `scenes()` over
every process's devices, and process 0 writes the gathered images to an .npz file.
With NUM_PROCESSES 1 it is a plain process with --cpu-devices devices (the reference).

    python tests/_distributed_worker.py COORDINATOR NUM_PROCESSES PROCESS_ID OUT.npz
        [--scenes NAME,NAME] [--size test|full] [--repeat K] [--cpu-devices D] [--x64]
"""

from __future__ import annotations

import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
SCENES = os.path.join(ROOT, "examples", "scenes")


def scenes(size: str = "test"):
    """{name: scene}: a glass scene and a translucent one, small (pixel counts odd, so the
    last device's block is padded) or at their files' size ("full", for the benchmark)."""
    import jax.numpy as jnp

    import render

    if size == "full":
        return {"glass_sphere": render.load_scene(os.path.join(SCENES, "glass_sphere.toml"), dtype=jnp.float32),
                "milk_sphere": render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), dtype=jnp.float32,
                                                 spp=4, sss_samples=4, light_samples=1).with_camera(width=128, height=128)}
    glass = render.load_scene(os.path.join(SCENES, "glass_sphere.toml"), dtype=jnp.float32, spp=3)
    milk = render.load_scene(os.path.join(SCENES, "milk_sphere.toml"), dtype=jnp.float32,
                             spp=1, sss_samples=2, light_samples=1, max_depth=2)
    return {"glass_sphere": glass.with_camera(width=15, height=9),
            "milk_sphere": milk.with_camera(width=9, height=7)}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    coordinator, n, pid, out = argv[0], int(argv[1]), int(argv[2]), argv[3]
    repeat = int(argv[argv.index("--repeat") + 1]) if "--repeat" in argv else 0
    size = argv[argv.index("--size") + 1] if "--size" in argv else "test"
    names = argv[argv.index("--scenes") + 1].split(",") if "--scenes" in argv else None
    cpu_devices = int(argv[argv.index("--cpu-devices") + 1]) if "--cpu-devices" in argv else 1
    sys.path.insert(0, ROOT)
    import render

    # one process: a plain one, no runtime to join (the coordinator is not used)
    render.distributed.initialize(coordinator if n > 1 else None, n, pid, cpu_devices=cpu_devices, timeout_s=120)
    import jax
    import numpy as np

    if "--x64" in argv:
        jax.config.update("jax_enable_x64", True)
    images, times = {}, {}
    for name, scene in scenes(size).items():
        if names is not None and name not in names:
            continue
        t0 = time.perf_counter()
        images[name] = render.distributed.gather(render.render(scene, devices=None))
        times[f"{name}_first_s"] = time.perf_counter() - t0
        runs, cpu = [], []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            render.distributed.gather(render.render(scene, devices=None))
            runs.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)  # every thread of this process
        if runs:
            times[f"{name}_median_s"] = float(np.median(runs))
            # CPU seconds per render summed over the processes: what the work costs, which
            # the machine's load does not change (wall time under load is a share of it)
            mine = np.asarray([np.median(cpu)])
            if n > 1:
                from jax.experimental import multihost_utils

                mine = multihost_utils.process_allgather(mine)
            times[f"{name}_cpu_s"] = float(np.sum(mine))
    if render.distributed.is_main():
        np.savez(out, **images, **{k: np.float64(v) for k, v in times.items()},
                 devices=np.int64(len(jax.devices())), processes=np.int64(jax.process_count()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
