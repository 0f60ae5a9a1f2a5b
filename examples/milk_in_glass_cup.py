"""A ball of whole milk inside an empty drinking glass: the seed's Figure 19, with no
cracks. Scene: examples/scenes/milk_in_glass_cup.toml.

    python examples/milk_in_glass_cup.py            # full setting
    python examples/milk_in_glass_cup.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("milk_in_glass_cup", "milk_in_glass_cup.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
