"""The README's "Python API in five lines" block runs as written, from a folder outside the
repository that holds decoy ``models/`` and ``inference/`` packages (a user's own project)."""

import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _api_block() -> str:
    text = README.read_text()
    section = text.split("## Python API in five lines", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_python_api_runs_from_a_user_folder(tmp_path):
    for name in ("models", "inference", "reports"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "__init__.py").write_text("X = 1\n")
    script = tmp_path / "user_script.py"
    script.write_text(_api_block())
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = proc.stdout
    # the ArviZ summary table names every pose site, then the ESS before resampling follows
    for site in ("x0", "y0", "theta0"):
        assert re.search(rf"^{site}\s", out, re.M), out
    ess = float(out.split()[-1])
    assert 1.0 <= ess <= 2000.0, out
