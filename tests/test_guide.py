"""The user guide cannot rot: every ```bash block of docs/guide.md runs, in order, in an empty
folder (outside packages are pip-installed into a private target folder)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "guide.md"
FENCE = re.compile(r"^```bash\n(.*?)^```", re.S | re.M)


def bash_blocks(text: str) -> list[str]:
    return [m.group(1) for m in FENCE.finditer(text)]


def test_guide_has_runnable_blocks_for_every_section():
    blocks = bash_blocks(GUIDE.read_text())
    script = "\n".join(blocks)
    for command in ("data synth", "new-predictor", "train", "eval", "score", "ensemble",
                    "compare", "reproduce", "submit", "plot scene", "plot curves",
                    "closed-loop"):
        assert f"trajbench {command}" in script, command


def test_every_guide_command_runs(tmp_path):
    site = tmp_path / "site"
    env = {
        **os.environ,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        "PIP_TARGET": str(site),
        "PYTHONPATH": str(site),
        "PIP_DISABLE_PIP_VERSION_CHECK": "1",
        # PIP_TARGET would leak into the isolated build environment
        "PIP_NO_BUILD_ISOLATION": "0",
    }
    work = tmp_path / "work"
    work.mkdir()
    script = "set -euo pipefail\n" + "\n".join(bash_blocks(GUIDE.read_text()))
    run = subprocess.run(["bash", "-c", script], cwd=work, env=env, capture_output=True,
                         text=True, timeout=1200)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-4000:]
    assert (work / "results" / "compare-synthetic-smoke.md").is_file()
    assert (work / "runs" / "my_net" / "DONE").is_file()
    assert (work / "runs" / "ensemble.parquet").is_file()
    assert (work / "submission.h5").is_file() and (work / "scene.png").stat().st_size > 10_000
    assert (work / "closed-loop" / "closed_loop.json").is_file()
    assert "my_net" in run.stdout
