"""The README is a user's manual that stays true: its commands parse as written, the fast ones run (with small
options appended), the files it names exist, its results table is the one the benchmarks' results files
make, and neither it nor the docs or the code carry measurement history."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


def readme_commands() -> list[list[str]]:
    """Every command line of the README's ```bash blocks (continuations joined, `&&` chains split)."""
    cmds = []
    for block in re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S):
        text = re.sub(r"\\\n\s*", " ", block)
        for line in text.splitlines():
            line = line.split(" #", 1)[0].strip()
            if not line or line.startswith("#"):
                continue
            for part in line.split("&&"):
                cmds.append(shlex.split(part.strip()))
    return cmds


def _strip_env(argv: list[str]) -> list[str]:
    while argv and re.match(r"^[A-Z_]+=", argv[0]):
        argv = argv[1:]
    return argv


def inf3dp_commands() -> list[list[str]]:
    return [a[1:] for a in map(_strip_env, readme_commands()) if a and a[0] == ".venv/bin/inf3dp"]


def test_readme_is_short_and_has_the_two_setup_commands():
    lines = README.read_text().splitlines()
    assert len(lines) <= 300, f"README.md has {len(lines)} lines (at most 300)"
    cmds = [" ".join(c) for c in readme_commands()]
    assert "./install.sh" in cmds and ".venv/bin/inf3dp demo --out out/demo" in cmds
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python -m pytest -q" in cmds
    ci = (REPO / ".ci" / "run").read_text()
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python -m pytest -q" in ci


def test_every_readme_command_parses():
    """Each `inf3dp` command is accepted by the real argument parser; every path it names under the
    repository exists; every script or program it starts exists."""
    from inf3dp_ros.cli import build_parser

    cmds = inf3dp_commands()
    assert len(cmds) >= 8
    for argv in cmds:
        try:
            build_parser().parse_args(argv)
        except SystemExit as e:
            pytest.fail(f"README command `inf3dp {' '.join(argv)}` does not parse (exit {e.code})")
        for a in argv:
            if a.startswith(("examples/", "robot/")):
                assert (REPO / a).exists(), f"README command names a missing file {a}"
    for argv in map(_strip_env, readme_commands()):
        if argv[0].startswith("./"):
            assert os.access(REPO / argv[0], os.X_OK), argv[0]
        if argv[:1] == [".venv/bin/python"] and argv[1].startswith("benchmarks/"):
            assert (REPO / argv[1]).is_file(), argv[1]


def test_readme_links_and_named_files_exist():
    text = README.read_text()
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        if target.startswith("http"):
            continue
        assert (REPO / target).exists(), f"README links to a missing {target}"
    for path in re.findall(r"`((?:inf3dp_ros|nodes|msgs_schemas|robot|examples|benchmarks|docs)/[\w./-]*)`", text):
        assert (REPO / path).exists(), f"README names a missing {path}"
    for cmd in ["fields_bench.py", "toolpath_bench.py", "motion_bench.py", "robot_bench.py", "ros_bench.py"]:
        assert f"benchmarks/{cmd}" in text


def test_results_table_is_generated_from_the_results_files():
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "readme_table.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_no_session_history_in_readme_docs_or_code():
    files = [README, *REPO.glob("docs/**/*.md")]
    for d in ("inf3dp_ros", "nodes", "benchmarks", "tests"):
        files += [p for p in (REPO / d).rglob("*.py")]
    hits = []
    for f in files:
        if f == Path(__file__):
            continue
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if re.search(r"\bsession\b", line, flags=re.I):
                hits.append(f"{f.relative_to(REPO)}:{i}: {line.strip()}")
    assert not hits, "history in the docs or code:\n" + "\n".join(hits)


def _run(argv: list[str], tmp: Path, env: dict, timeout: float = 600) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", *argv], cwd=tmp, env=env, capture_output=True,
                       text=True, timeout=timeout)
    return r


@pytest.mark.slow
def test_readme_quick_start_runs_with_small_options(tmp_path):
    """The README's planning commands, as written, with options appended that make the part small and the
    training short: `inf3dp plan` (fields and toolpath), then the toolpath and motion commands on its plan;
    the pictures the quick start names are there. (The robot stage's command parses above; on a briefly
    trained plan its travel replanning takes minutes, and tests/test_robot_*.py run it on synthetic plans.)"""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    (tmp_path / "examples").symlink_to(REPO / "examples")
    cmds = inf3dp_commands()
    plan_cmd = next(c for c in cmds if c[0] == "plan")
    out = Path(plan_cmd[plan_cmd.index("--out") + 1])
    small_fields = ["--height", "25", "--sdf-steps", "40", "--guidance-steps", "12", "--infill-steps", "4",
                    "--quiet"]
    r = _run([*plan_cmd, *small_fields, "--spacing", "4", "--layer-height", "2", "--stop-after", "toolpath"],
             tmp_path, env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    # the stage commands work on one plan directory: point the README's at the one just made
    stage_dir = next(c[1] for c in cmds if c[0] == "toolpath")
    small = {"toolpath": ["--spacing", "4", "--layer-height", "2", "--bead-width", "2", "--quiet"],
             "motion": ["--epochs", "2", "--max-refinements", "0", "--time-limit", "20", "--no-verify-beads",
                        "--quiet"]}
    for stage in ("toolpath", "motion"):
        argv = next(c for c in cmds if c[0] == stage)
        argv = [str(out) if a == stage_dir else a for a in argv]
        r = _run([*argv, *small[stage]], tmp_path, env)
        # 3 = ran, but the plan is not clean (a tiny, briefly trained part may keep a colliding waypoint)
        assert r.returncode in (0, 3), f"inf3dp {' '.join(argv)}: rc {r.returncode}\n{r.stderr[-2000:]}"
    text = README.read_text()
    quick = text[text.index("## Quick start"):text.index("## The stages")]
    robot_src = (REPO / "inf3dp_ros" / "robot" / "pipeline.py").read_text()
    for png in re.findall(r"`(\w+\.png)`", quick):
        if png.startswith("trajectory_"):
            assert f'"{png}"' in robot_src, f"the quick start names {png}; the robot stage writes none"
        elif png != "summary.png":
            assert (tmp_path / out / png).is_file(), f"the quick start names {png}; the plan has none"
    assert (tmp_path / out / "motion.npz").is_file()
