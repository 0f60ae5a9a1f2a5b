"""The table of translucent presets in docs/scenes.md, made from dipole/data/materials.toml.

    python docs/presets_table.py           # print the table
    python docs/presets_table.py --write   # replace it in docs/scenes.md

tests/test_docs_scenes.py checks that docs/scenes.md holds exactly this table.
"""

from __future__ import annotations

import os
import sys

BEGIN = "<!-- presets: written by docs/presets_table.py from dipole/data/materials.toml; do not edit by hand -->"
END = "<!-- end of presets -->"
SCENES_MD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "scenes.md")


def _rgb(v) -> str:
    return ", ".join(repr(float(x)) for x in v)  # as written in the file


def table() -> str:
    """The Markdown table: one row per preset, in the order of the file."""
    import dipole

    rows = [
        "| preset | material | sigma_a (1/mm, R, G, B) | sigma_s (1/mm, R, G, B) | g | ior | source | dipole |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, p in dipole.presets.items():
        g = {float(x) for x in p.g}
        g_text = repr(g.pop()) if len(g) == 1 else _rgb(p.g)
        table_name = {"jensen2001": "Jensen 2001", "narasimhan2006": "Narasimhan 2006"}.get(p.table, p.table)
        rows.append(f"| `{name}` | {p.label} | {_rgb(p.sigma_a)} | {_rgb(p.sigma_s)} | {g_text} | "
                    f"{float(p.eta)!r} | {table_name} | {'valid' if p.dipole_valid else 'albedo < 0.95'} |")
    return "\n".join(rows)


def block() -> str:
    return f"{BEGIN}\n{table()}\n{END}"


def current(text: str) -> str | None:
    """The generated block as it stands in `text` (None when its markers are missing)."""
    i, j = text.find(BEGIN), text.find(END)
    if i < 0 or j < i:
        return None
    return text[i:j + len(END)]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv == ["--write"]:
        with open(SCENES_MD, encoding="utf-8") as f:
            text = f.read()
        old = current(text)
        if old is None:
            print(f"{SCENES_MD}: markers {BEGIN!r} ... {END!r} not found", file=sys.stderr)
            return 2
        with open(SCENES_MD, "w", encoding="utf-8") as f:
            f.write(text.replace(old, block()))
        return 0
    if argv:
        print(__doc__, file=sys.stderr)
        return 2
    print(table())
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # the repository
    sys.exit(main())
