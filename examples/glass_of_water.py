"""A glass filled half-way with water: the seed's Figure 7, free of its speckles. The
water overlaps the glass wall (a higher priority), so glass -> water is one interface
and no two surfaces coincide. Scene: examples/scenes/glass_of_water.toml.

    python examples/glass_of_water.py            # full setting
    python examples/glass_of_water.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("glass_of_water", "glass_of_water.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
