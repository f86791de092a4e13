"""CI runs what the README tells a new user to run."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command():
    """Catches a README test command and a `.ci/run` that part (one edited, not the other)."""
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"Run the tests:\s*```bash\n(.*?)\n```", readme, re.S)
    assert block, "README: no 'Run the tests:' command block"
    command = block.group(1).strip()
    lines = [l.strip() for l in (ROOT / ".ci" / "run").read_text().splitlines() if l.strip() and not l.lstrip().startswith("#")]
    assert lines[-1] == command
