"""A sphere of skim milk inside a glass sphere: the seed's Figure 18. The milk is lit
through the glass (shadow rays cross the glass with its Fresnel transmittance).
Scene: examples/scenes/milk_in_glass_sphere.toml.

    python examples/milk_in_glass_sphere.py            # full setting
    python examples/milk_in_glass_sphere.py --quick    # seconds
"""

from _example_common import example, script_main


def main(argv=None):
    return example("milk_in_glass_sphere", "milk_in_glass_sphere.toml", __doc__, argv)


if __name__ == "__main__":
    script_main(main)
