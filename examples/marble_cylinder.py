"""A capped marble cylinder on a checkered table: the seed rendered its cylinders black;
here the side and the top cap glow with subsurface light everywhere.
Scene: examples/scenes/marble_cylinder.toml.

    python examples/marble_cylinder.py            # full setting
    python examples/marble_cylinder.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("marble_cylinder", "marble_cylinder.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
