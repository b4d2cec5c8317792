#!/usr/bin/env python
"""Put the current benchmark tables into the README, between its BENCHMARK TABLE markers.

    python benchmarks/readme_table.py      # after benchmarks/run.py and benchmarks/real.py

Takes from ``benchmarks/results/standard.md`` the targets, the medium-noise accuracy rows, the
speed table and the scaling exponents, and from ``real.md`` its table; everything outside the
markers (the prose that reads the tables) is left as it is.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN = (
    "<!-- BENCHMARK TABLE: from benchmarks/results/standard.md and real.md"
    " (benchmarks/readme_table.py) -->"
)
END = "<!-- /BENCHMARK TABLE -->"


def section(md: list[str], title: str) -> list[str]:
    i = next(k for k, line in enumerate(md) if line.startswith("## " + title))
    j = next((k for k in range(i + 1, len(md)) if md[k].startswith("## ")), len(md))
    return md[i + 1 : j]


def tables(results: Path) -> list[str]:
    md = (results / "standard.md").read_text(encoding="utf-8").splitlines()
    acc = section(md, "Accuracy")
    scaling = section(md, "Scaling")
    exponents = scaling[next(k for k, line in enumerate(scaling) if "| exponent" in line) :]
    out = [
        md[2],
        "",
        "### Targets",
        "",
        *[x for x in section(md, "Targets") if x.startswith("|")],
        "",
        "### Accuracy at medium noise (0.3 px), mean (min-max) over 3 seeds",
        "",
        *[x for x in acc if x.startswith(("| scenario", "|---"))][:2],
        *[x for x in acc if x.startswith("| ") and "medium" in x],
        "",
        "### Speed: rendered 640x480 images, detection included, one job at a time",
        "",
        *[x for x in section(md, "Speed") if x.startswith("|")],
        "",
        "### Scaling: time ~ n^k (detections-only, one job at a time)",
        "",
        *[x for x in exponents if x.startswith("|")],
        "",
        *[x for x in scaling if x.startswith("- ")],
    ]
    real = results / "real.md"
    if real.is_file():
        out += [
            "",
            "### Real recordings (`benchmarks/real.py`)",
            "",
            *[x for x in real.read_text(encoding="utf-8").splitlines() if x.startswith("|")],
        ]
    return out


def main() -> int:
    readme = ROOT / "README.md"
    text = readme.read_text(encoding="utf-8")
    if BEGIN not in text or END not in text:
        print(f"{readme}: no {BEGIN} ... {END} markers", file=sys.stderr)
        return 2
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    body = "\n".join(tables(ROOT / "benchmarks" / "results"))
    readme.write_text(f"{head}{BEGIN}\n\n{body}\n\n{END}{tail}", encoding="utf-8")
    print(f"updated {readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
