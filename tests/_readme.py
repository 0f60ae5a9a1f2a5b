"""README.md's quantitative tables, read by the tests that check them.

A table is found by its header cells (not by its position in the file), so that updating
a table means rerunning the script that prints it and pasting its output over the old
rows: the tests read the new numbers. The command line that produced a table is read from
the text above it (the last `python benchmarks/NAME.py ...` before the table), so the
tests also follow a change of settings.
"""

from __future__ import annotations

import os
import re
import shlex
from dataclasses import dataclass

README = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "README.md")


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    before: str  # the README's text before the table (for its command line)

    def column(self, name: str, after: str | None = None) -> int:
        """Index of the header cell `name` (the first one after the cell `after`, for
        headers that repeat a name: "... rel. RMSE | mean error | ... | mean error")."""
        start = 0 if after is None else self.header.index(after) + 1
        return self.header.index(name, start)

    def records(self, *names: str) -> dict[tuple[str, ...], tuple[str, ...]]:
        """The rows keyed by the cells of the columns `names` (e.g. ("scene", "model"))."""
        idx = [self.column(n) for n in names]
        out = {}
        for row in self.rows:
            key = tuple(row[i] for i in idx)
            if key in out:
                raise AssertionError(f"README.md: table {self.header}: two rows for {key}")
            out[key] = row
        return out

    def command(self, script: str) -> dict[str, str]:
        """The flags of the last `python benchmarks/SCRIPT ...` command in the text before
        the table, as {"--spp": "64", ...} (a flag without a value maps to "")."""
        hits = re.findall(rf"`python (?:benchmarks/)?{re.escape(script)}([^`]*)`", self.before)
        if not hits:
            raise AssertionError(f"README.md: no `python benchmarks/{script} ...` command before the table "
                                 f"{' | '.join(self.header)}")
        words = shlex.split(hits[-1])
        flags: dict[str, str] = {}
        i = 0
        while i < len(words):
            w = words[i]
            if w.startswith("--") and "=" in w:
                k, v = w.split("=", 1)
                flags[k] = v
            elif w.startswith("--") and i + 1 < len(words) and not words[i + 1].startswith("--"):
                flags[w] = words[i + 1]
                i += 1
            elif w.startswith("--"):
                flags[w] = ""
            i += 1
        return flags


def _cells(line: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in line.strip().strip("|").split("|"))


def tables(path: str = README) -> list[Table]:
    """Every markdown table of the file: a header line, a |---| line, then rows."""
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    out = []
    i = 0
    while i + 1 < len(lines):
        if lines[i].lstrip().startswith("|") and re.fullmatch(r"\s*\|(\s*:?-+:?\s*\|)+\s*", lines[i + 1]):
            header = _cells(lines[i])
            j = i + 2
            rows = []
            while j < len(lines) and lines[j].lstrip().startswith("|"):
                rows.append(_cells(lines[j]))
                j += 1
            out.append(Table(header, tuple(rows), "\n".join(lines[:i])))
            i = j
        else:
            i += 1
    return out


def table(*header: str, path: str = README) -> Table:
    """The one table whose header starts with the cells `header`."""
    found = [t for t in tables(path) if t.header[:len(header)] == header]
    if len(found) != 1:
        raise AssertionError(f"README.md: expected one table with header {' | '.join(header)} ..., found "
                             f"{len(found)}")
    return found[0]


def percent(cell: str) -> float:
    """'13.5%', '+1.5 %', '-6.3%' -> 0.135, 0.015, -0.063 (a footnote mark like '256*' is
    not a percentage: error)."""
    m = re.fullmatch(r"([+-]?\d+(?:\.\d+)?)\s*%", cell.strip().replace("\u2212", "-"))
    if not m:
        raise AssertionError(f"README.md: expected a percentage, found {cell!r}")
    return float(m.group(1)) / 100


def printed_to(cell: str) -> float:
    """Half the last printed digit of a number or percentage, as a fraction
    ('13.5%' -> 0.0005, '0.31' -> 0.005)."""
    s = cell.strip().rstrip("%").strip()
    decimals = len(s.split(".")[1]) if "." in s else 0
    scale = 100 if cell.strip().endswith("%") else 1
    return 0.5 * 10.0 ** (-decimals) / scale
