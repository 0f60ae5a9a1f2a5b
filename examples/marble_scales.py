"""The same marble at three scales (2, 10 and 50 mm per scene unit, left to right): the
seed's Figure 17. The smaller the object, the more light passes through it.
Scene: examples/scenes/marble_scales.toml.

    python examples/marble_scales.py            # full setting
    python examples/marble_scales.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("marble_scales", "marble_scales.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
