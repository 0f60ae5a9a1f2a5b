"""`glassmilk presets [NAME ...]`: the measured scattering presets a translucent material
can name (``preset = "wholemilk"``), with their coefficients, units and sources, read
from dipole's table (dipole/data/materials.toml) without starting JAX."""

from __future__ import annotations

import json

from .common import UsageError


def register(sub) -> None:
    p = sub.add_parser(
        "presets", help="list the measured scattering presets (coefficients, units, sources)",
        description="Print every preset of the measured-material table (Jensen et al. 2001, Narasimhan et al. "
                    "2006): its name for a scene file's `preset` key, sigma_a and sigma_s (unreduced) in 1/mm per "
                    "RGB channel, g, eta, whether the dipole is valid for it, and where each number comes from.")
    p.add_argument("names", nargs="*", metavar="NAME", help="only these presets (default: all)")
    p.add_argument("--json", action="store_true", help="print one JSON object (name -> fields) instead")
    p.set_defaults(func=cmd_presets)


def _rgb(v) -> str:
    return " ".join(f"{float(x):9.5g}" for x in v)


def cmd_presets(args) -> int:
    import difflib

    from dipole import preset_table, preset_units

    table = preset_table()
    for name in args.names:
        if name not in table:
            near = difflib.get_close_matches(name, table, n=3, cutoff=0.5)
            hint = f" (did you mean {', '.join(near)}?)" if near else ""
            raise UsageError(f"unknown preset {name!r}{hint}; `glassmilk presets` lists them all")
    rows = [table[n] for n in (args.names or table)]
    unit = preset_units().get("sigma", "mm^-1")
    if args.json:
        print(json.dumps({r.name: dict(label=r.label, table=r.table, sigma_a=r.sigma_a.tolist(),
                                       sigma_s=r.sigma_s.tolist(), g=r.g.tolist(), eta=float(r.eta),
                                       units={"sigma_a": unit, "sigma_s": unit, "g": "1", "eta": "1"},
                                       dipole_valid=r.dipole_valid, source=r.source, notes=list(r.notes))
                          for r in rows}, indent=1))
        return 0
    print(f"Measured presets ({len(rows)}), from dipole/data/materials.toml. sigma_a, sigma_s in {unit} "
          f"(1/mm; unreduced sigma_s, sigma_s' = sigma_s (1 - g)), per channel R G B; g and eta "
          f"(n_material / n_outside) dimensionless. Jensen 2001 rows give sigma_s' only: stored as sigma_s "
          f"with g = 0. 'dipole: no' marks a reduced albedo below 0.95 (use single scattering).")
    for r in rows:
        print()
        print(f"{r.name}  ({r.label}; table {r.table}; eta {float(r.eta):g}; dipole: {'yes' if r.dipole_valid else 'no'})")
        print(f"  sigma_a [1/mm] {_rgb(r.sigma_a)}")
        print(f"  sigma_s [1/mm] {_rgb(r.sigma_s)}")
        print(f"  g              {_rgb(r.g)}")
        print(f"  source: {r.source}")
        for note in r.notes:
            print(f"  note: {note}")
    return 0
