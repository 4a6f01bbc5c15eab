"""The README's quick tour, replayed command by command as written (iterations cut to a few), so it cannot drift.

Only the iteration counts are changed (`--max-num-iterations N` and `--train.iters N` to 4) and `ns-viewer` is
skipped (it serves until stopped; tools/viewer_screenshot.py checks it in a browser). Runs in a fresh folder.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"
REPO = README.parent


def tour_commands() -> list:
    text = README.read_text()
    block = re.search(r"## Quick tour\n.*?```bash\n(.*?)```", text, re.S)
    assert block, "README has no '## Quick tour' bash block"
    joined = re.sub(r"\\\n\s*", " ", block.group(1))
    commands = []
    for line in joined.splitlines():
        line = line.split("  #")[0].strip()
        if line and not line.startswith("#"):
            commands.append(line)
    return commands


def shorten(command: str) -> str:
    command = re.sub(r"--max-num-iterations \d+", "--max-num-iterations 4", command)
    return re.sub(r"--train\.iters \d+", "--train.iters 4", command)


def test_the_tour_has_the_commands_the_readme_promises():
    cmds = tour_commands()
    firsts = [shlex.split(c.split("=", 1)[-1] if c.startswith("S=") else c)[0] for c in cmds]
    for tool in ("reliable-depth", "ns-train", "ns-eval", "ns-viewer"):
        assert tool in firsts
    assert any("--max-num-iterations" in c for c in cmds if c.startswith("ns-train"))


def test_the_readme_tour_runs_as_written(tmp_path):
    env = dict(os.environ, TORCHDYNAMO_DISABLE="1", PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}")
    # the tour runs from the repository root (it names reliable_depth/assets/...); its outputs go to a temp copy of
    # the relative paths it writes
    work = tmp_path / "repo"
    work.mkdir()
    (work / "reliable_depth").symlink_to(REPO / "reliable_depth")
    script = "set -euo pipefail\n" + "\n".join(shorten(c) for c in tour_commands() if not c.startswith("ns-viewer"))
    proc = subprocess.run(["bash", "-c", script], cwd=work, env=env, capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (work / "eval.json").exists()
    assert list((work / "runs").rglob("summary.json"))
