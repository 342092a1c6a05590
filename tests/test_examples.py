"""Every script in ``examples/`` and the Python blocks of ``docs/api.md`` run to completion."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
TIMEOUT_S = 120


def _run(args, cwd):
    # warnings are errors, as in the test suite; run from an empty folder so nothing lands in the repo
    return subprocess.run(
        [sys.executable, "-W", "error", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )


def test_there_are_examples():
    assert len(EXAMPLES) >= 3


@pytest.mark.parametrize("script", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_runs(script, tmp_path):
    proc = _run([str(script)], tmp_path)
    assert proc.returncode == 0, f"{script.name} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    assert proc.stdout.strip(), f"{script.name} printed nothing"


def test_planner_api_page_runs(tmp_path):
    """The inline ``python`` blocks of docs/api.md, in order, as one script (snippet includes are
    the example scripts, run above)."""
    text = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    blocks = [b for b in re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M) if "--8<--" not in b]
    assert len(blocks) >= 2
    script = tmp_path / "api_page.py"
    script.write_text("\n\n".join(blocks), encoding="utf-8")
    proc = _run([str(script)], tmp_path)
    assert proc.returncode == 0, f"docs/api.md blocks exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    assert "aia" in proc.stdout


def test_readme_planner_example_runs(tmp_path):
    """The planner API example of README.md runs and shows avoidance in advance."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    (block,) = [b for b in re.findall(r"^```python\n(.*?)^```", text, flags=re.S | re.M) if "MPCPlanner" in b]
    script = tmp_path / "readme_example.py"
    script.write_text(block, encoding="utf-8")
    proc = _run([str(script)], tmp_path)
    assert proc.returncode == 0, f"README example exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    assert proc.stdout.startswith("aia")
