"""One image over several processes (hosts) with JAX's distributed runtime.

In every process, first::

    import render
    render.distributed.initialize("node001:12345", num_processes=2, process_id=I)
    scene = render.load_scene("scene.toml")
    image = render.distributed.gather(render.render(scene, devices=None))
    if render.distributed.is_main():
        render.write_image("out.exr", image)

docs/distributed.md says how to start the processes (by hand, under SLURM, on GPUs).
"""

from ._distributed import (
    DistributedError as DistributedError,
    check_address as check_address,
    gather as gather,
    initialize as initialize,
    is_main as is_main,
    process_count as process_count,
    process_index as process_index,
)

__all__ = ["DistributedError", "gather", "initialize", "is_main", "process_count", "process_index"]
