"""Where the benchmarks write what they measured: ``benchmarks/results/<name>.json`` and ``<name>.md``.

Each results file records the machine (CPU model, cores, memory, load average before and after), the commit
(and whether the tree had uncommitted changes), the date, the exact command, the headline figures (each with
its unit and, where an issue names one, its target) and the benchmark's full figures. ``readme_table.py``
builds the README's results table from the headline figures of every results file; nothing in that table is
typed by hand.

    from results import Recorder
    rec = Recorder("toolpath")            # at the start: notes the load average and the time
    rec.headline("bunny 150 mm, toolpath", 67_242, "waypoints/s", target=">= 100,000")
    rec.write(figures)                    # at the end: writes both files, prints their paths
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def machine() -> dict:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gib = round(int(line.split()[1]) / 2**20, 1)
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": mem_gib, "os": platform.platform(),
            "python": platform.python_version(), "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        pass
    return info


@dataclass
class Headline:
    """One figure for the README's results table."""

    what: str
    value: float | int | str
    unit: str = ""
    target: str = ""


@dataclass
class Recorder:
    """Collects one benchmark run's figures and writes its results files."""

    name: str
    started: float = field(default_factory=time.time)
    load_start: float = field(default_factory=lambda: os.getloadavg()[0])
    headlines: list[Headline] = field(default_factory=list)

    def headline(self, what: str, value, unit: str = "", target: str = "") -> None:
        self.headlines.append(Headline(what, value, unit, target))

    def write(self, figures: dict, out_dir: Path | None = None) -> Path:
        out_dir = Path(out_dir) if out_dir else RESULTS
        out_dir.mkdir(parents=True, exist_ok=True)
        commit = _git("rev-parse", "HEAD")
        doc = {
            "benchmark": self.name,
            "command": " ".join(shlex.quote(a) for a in [Path(sys.executable).name, *sys.argv]),
            "date": _dt.datetime.fromtimestamp(self.started, _dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "wall_s": round(time.time() - self.started, 1),
            "commit": commit,
            "uncommitted_changes": bool(_git("status", "--porcelain", "--untracked-files=no")),
            "machine": {**machine(), "load_average_start": round(self.load_start, 2),
                        "load_average_end": round(os.getloadavg()[0], 2)},
            "headline": [asdict(h) for h in self.headlines],
            "figures": figures,
        }
        js = out_dir / f"{self.name}.json"
        js.write_text(json.dumps(doc, indent=2, default=_jsonable) + "\n")
        (out_dir / f"{self.name}.md").write_text(render_markdown(doc))
        print(f"results written: {js.relative_to(ROOT) if js.is_relative_to(ROOT) else js} (+ .md)")
        return js


def _jsonable(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:
        pass
    return str(o)


def fmt(v) -> str:
    """A figure as the tables print it: thousands separators, 3 significant decimals."""
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, int):
        return f"{v:,}"
    if isinstance(v, float):
        if v != v:
            return "nan"
        if abs(v) >= 1000:
            return f"{v:,.0f}"
        if abs(v) >= 100:
            return f"{v:.1f}"
        if abs(v) >= 0.01 or v == 0:
            return f"{v:.3g}"
        return f"{v:.2e}"
    return str(v)


def render_markdown(doc: dict) -> str:
    m = doc["machine"]
    lines = [
        f"# Benchmark `{doc['benchmark']}`",
        "",
        f"- command: `{doc['command']}`",
        f"- date: {doc['date']}, wall time {doc['wall_s']} s",
        f"- commit: `{doc['commit'][:12]}`" + (" (with uncommitted changes)" if doc["uncommitted_changes"] else ""),
        f"- machine: {m.get('cpu')}, {m.get('cores')} cores, {m.get('memory_gib')} GiB; {m.get('os')}; "
        f"Python {m.get('python')}, torch {m.get('torch', '-')} ({m.get('torch_threads', '-')} threads), "
        f"OMP_NUM_THREADS={m.get('omp_num_threads')}; load average {m['load_average_start']} at the start, "
        f"{m['load_average_end']} at the end",
        "",
        "| figure | value | target |",
        "|---|---|---|",
    ]
    for h in doc["headline"]:
        lines.append(f"| {h['what']} | {fmt(h['value'])} {h['unit']} | {h['target'] or '-'} |")
    lines += ["", "## All figures", "", "```json", json.dumps(doc["figures"], indent=2, default=_jsonable), "```", ""]
    return "\n".join(lines)


def load_all(results_dir: Path | None = None) -> list[dict]:
    d = Path(results_dir) if results_dir else RESULTS
    return [json.loads(p.read_text()) for p in sorted(d.glob("*.json"))]
