"""The README's "Python API in five lines" block runs as written, from a folder outside the
repository that holds decoy ``models/`` and ``inference/`` packages (a user's own project)."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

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


def _session_block() -> str:
    section = README.read_text().split("## Using it with a real gripper", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


ROBOT = '''
import jax, numpy as np
from probgrasp import sim
from probgrasp.models import load_scenario


class Robot:  # a simulated robot: the paper's object at its true pose
    sc = load_scenario("paper")
    t = 0

    def close_fingers_at(self, grasp):
        self.t += 1
        self.grasp = np.asarray(grasp, np.float32)
        s = self.sc.sensor
        d, touched = sim.sense(jax.random.key(self.t), self.sc.shape, self.sc.gripper_model,
                               np.asarray(grasp, np.float32), np.asarray(self.sc.object.true_pose),
                               s.noise_sd, s.contact_error)
        return float(d[0]), float(d[1]), bool(touched[0]), bool(touched[1])

    def lift(self):  # drawn from the scenario's declared outcome model at the true pose
        held = bool(sim.lift_outcome(jax.random.key(1000 + self.t), self.sc.stability, self.grasp,
                                     np.asarray(self.sc.object.true_pose)))
        print("lift", self.t, held)
        return held


robot = Robot()
'''


@pytest.mark.slow
def test_readme_session_loop_runs_from_a_user_folder(tmp_path):
    """The README's robot loop, with a simulated robot, from a user's folder: it lifts where the
    stop says, records each outcome, ends on a lift that held (or the attempt cap), and leaves a
    session on disk."""
    script = tmp_path / "robot_program.py"
    script.write_text(ROBOT + _session_block())
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lift = proc.stdout.strip().splitlines()[-1]
    assert lift.startswith("lift "), proc.stdout
    assert 1 <= int(lift.split()[1]) <= 6
    status = json.loads((tmp_path / "runs" / "s1" / "session.json").read_text())["status"]
    assert status["reason"] in ("observed-stable", "attempt-cap"), status
    assert (status["reason"] == "observed-stable") == (lift.split()[2] == "True"), (status, lift)
