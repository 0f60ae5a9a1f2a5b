"""An empty drinking glass on a checkered table: the seed's Figure 1, with 6 bounces,
15 shadow samples from the round (sphere) lamp and 20 antialiasing samples per pixel.
The glass is a glass cylinder with an air cylinder carving its cavity (docs/scenes.md).
Scene: examples/scenes/glass.toml.

    python examples/glass.py            # full setting
    python examples/glass.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("glass", "glass.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
