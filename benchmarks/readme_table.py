#!/usr/bin/env python3
"""Rebuild the README's results table from ``benchmarks/results/*.json`` (the headline figures each benchmark
wrote), between the markers ``<!-- results-table:begin -->`` and ``<!-- results-table:end -->``.

    .venv/bin/python benchmarks/readme_table.py           # rewrite the table in README.md
    .venv/bin/python benchmarks/readme_table.py --check   # exit 1 if README.md's table is not the generated one
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from results import RESULTS, ROOT, fmt, load_all  # noqa: E402  (this folder is not a package)

BEGIN, END = "<!-- results-table:begin -->", "<!-- results-table:end -->"


def table(results_dir: Path | None = None) -> str:
    docs = load_all(results_dir)
    rows = ["| benchmark | figure | value | target | measured |", "|---|---|---|---|---|"]
    rel = (Path(results_dir) if results_dir else RESULTS).relative_to(ROOT).as_posix()
    for d in docs:
        link = f"[{d['benchmark']}]({rel}/{d['benchmark']}.md)"
        when = f"{d['date'][:10]}, `{d['commit'][:7]}`, load {d['machine']['load_average_start']}"
        for h in d["headline"]:
            rows.append(f"| {link} | {h['what']} | {fmt(h['value'])} {h['unit']} | {h['target'] or '-'} | {when} |")
    if len(rows) == 2:
        rows.append("| - | no results yet: run the benchmarks | | | |")
    return "\n".join(rows)


def splice(readme: str, tbl: str) -> str:
    if BEGIN not in readme or END not in readme:
        raise SystemExit(f"README.md has no {BEGIN} ... {END} markers")
    head, rest = readme.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{tbl}\n{END}{tail}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 when the table is out of date")
    ap.add_argument("--readme", default=str(ROOT / "README.md"))
    a = ap.parse_args()
    path = Path(a.readme)
    old = path.read_text()
    new = splice(old, table())
    if a.check:
        if new != old:
            print("README.md's results table differs from benchmarks/results/: run benchmarks/readme_table.py")
            return 1
        return 0
    path.write_text(new)
    print(f"{path}: results table rebuilt from {RESULTS.relative_to(ROOT)}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
