"""Skim milk (left) and whole milk (right), side by side: the seed's Figure 16. Skim
milk absorbs less and scatters less, so it is bluish and more translucent.
Scene: examples/scenes/skim_vs_whole.toml.

    python examples/skim_vs_whole.py            # full setting
    python examples/skim_vs_whole.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("skim_vs_whole", "skim_vs_whole.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
