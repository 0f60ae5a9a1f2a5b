"""One image over several processes (render.distributed) against one process, on this
machine: median render time after compilation (the gather included), for glass_sphere
(its file: 256x192, 16 spp) and milk_sphere (128x128, 4 spp, 4 sss samples, 1 light sample).

Rows: 1 process with 1 CPU device, 1 process with P devices (shard_map inside one
process, what `glassmilk render` does on one machine), P processes with 1 device each
(JAX's distributed runtime on localhost, gloo collectives: what several hosts do, here
sharing one machine's cores). Besides wall time, the CPU seconds of a render summed over
the processes: on a loaded machine wall time measures the scheduler's share of the cores
(two processes get two shares), CPU time measures the work.

    python benchmarks/distributed.py [--processes P] [--repeat K]
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
WORKER = os.path.join(ROOT, "tests", "_distributed_worker.py")
SCENES = ("glass_sphere", "milk_sphere")


def run(processes: int, cpu_devices: int, repeat: int) -> dict:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "out.npz")
        t0 = time.perf_counter()
        procs = [subprocess.Popen([sys.executable, WORKER, f"127.0.0.1:{port}", str(processes), str(i), out,
                                   "--size", "full", "--repeat", str(repeat), "--cpu-devices", str(cpu_devices)],
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                 for i in range(processes)]
        logs = [p.communicate()[0] for p in procs]
        wall = time.perf_counter() - t0
        if any(p.returncode for p in procs):
            sys.exit("\n".join(logs))
        got = dict(np.load(out))
    got["wall_s"] = wall
    return got


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    P = args.processes
    configs = [("1 process x 1 device", 1, 1), (f"1 process x {P} devices", 1, P), (f"{P} processes x 1 device", P, 1)]
    load = os.getloadavg()
    print(f"{os.cpu_count()} CPU cores, load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} at the start; "
          f"median of {args.repeat} renders after the first (compile), gather included")
    rows, images = [], {}
    for label, procs, devs in configs:
        r = run(procs, devs, args.repeat)
        rows.append((label, r))
        for name in SCENES:
            images.setdefault(name, []).append(r[name])
        print(f"  {label}: done in {r['wall_s']:.1f} s wall", flush=True)
    base = rows[0][1]
    print()
    print("| configuration | " + " | ".join(f"{n}: wall (s) | speed-up | CPU (s) | CPU / 1 device" for n in SCENES) + " |")
    print("|---|" + "---|---|---|---|" * len(SCENES))
    for label, r in rows:
        cells = [f"{r[f'{n}_median_s']:.3f} | {base[f'{n}_median_s'] / r[f'{n}_median_s']:.2f}x | "
                 f"{r[f'{n}_cpu_s']:.3f} | {r[f'{n}_cpu_s'] / base[f'{n}_cpu_s']:.2f}" for n in SCENES]
        print(f"| {label} | " + " | ".join(cells) + " |")
    print("\nCPU: CPU seconds of one render summed over the processes (every thread); a ratio near 1 "
          "means the split costs no extra work, so on idle cores the wall time falls as 1 / devices")
    # the same blocks of pixels per device: bit for bit; one device: up to float rounding
    same = all(np.array_equal(images[n][1], images[n][2]) for n in SCENES)
    print(f"\n{P} processes x 1 device == 1 process x {P} devices, bit for bit: {same}")
    for n in SCENES:
        d = np.abs(images[n][2] - images[n][0])
        print(f"{n}: against 1 device, max |difference| {d.max():.3g} in {int(np.any(d > 0, axis=-1).sum())} "
              f"of {d.shape[0] * d.shape[1]} pixels (float rounding of the sharded program)")
    load = os.getloadavg()
    print(f"load average at the end: {load[0]:.1f} {load[1]:.1f} {load[2]:.1f}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
