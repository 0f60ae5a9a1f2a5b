"""A glass of milk: whole milk filling a cylindrical glass on a checkered table, the
image the seed renderer could not make (its cylinders rendered black and its nested media
cracked). Scene: examples/scenes/glass_of_milk.toml.

    python examples/glass_of_milk.py            # full setting
    python examples/glass_of_milk.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("glass_of_milk", "glass_of_milk.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
