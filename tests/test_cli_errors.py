"""Hostile and broken CLI input: one line on stderr, exit status 2, no traceback, nothing lost.

Most cases call the CLI entry point in-process (a subprocess per case would spend its time
importing JAX); one case runs the real console process to check that no traceback escapes.
"""

import subprocess
import sys
from types import SimpleNamespace

import pytest

from probgrasp.cli import main
from probgrasp.models import Scenario

_capsys = None


@pytest.fixture(autouse=True)
def _grab_capsys(capsys):
    global _capsys
    _capsys = capsys
    yield


def run_cli(*args):
    _capsys.readouterr()
    rc = main([str(a) for a in args])
    out = _capsys.readouterr()
    return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)


def test_real_process_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(Scenario().to_toml().replace("noise_sd = 0.05", "noise_sd = -1.0"))
    proc = subprocess.run(
        [sys.executable, "-m", "probgrasp.cli", "demo", "--scenario", str(bad), "--out", str(tmp_path / "r")],
        capture_output=True, text=True, timeout=300,
    )
    assert_one_line_error(proc, "sensor.noise_sd")


def assert_one_line_error(proc, *needles):
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    err = proc.stderr.strip()
    assert "Traceback" not in proc.stderr
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: ")
    for n in needles:
        assert n in err, (n, err)


def _scenario_file(tmp_path, text, name="bad.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


PAPER = Scenario().to_toml()


@pytest.mark.parametrize(
    ("mutate", "field"),
    [
        (lambda t: t + "\nbogus = 1\n", "bogus"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = -0.05"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = 0.0"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = nan"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", "noise_sd = inf"), "sensor.noise_sd"),
        (lambda t: t.replace("noise_sd = 0.05", 'noise_sd = "small"'), "sensor.noise_sd"),
        (lambda t: t.replace("n_particles = 2000", "n_particles = 0", 1), "filter.n_particles"),
        (lambda t: t.replace("true_pose = [", "true_pose = [1.0, "), "object.true_pose"),
        (lambda t: t.replace('model = "paper"', 'model = "nonexistent"'), "model"),
        (lambda t: t[: len(t) // 2] + "\n[[[", "not valid TOML"),
    ],
)
def test_bad_scenario_file_is_one_line_error(tmp_path, mutate, field):
    bad = _scenario_file(tmp_path, mutate(PAPER))
    proc = run_cli("demo", "--scenario", bad, "--out", tmp_path / "run")
    assert_one_line_error(proc, field)
    assert not (tmp_path / "run").exists()


def test_unreadable_scenario_file(tmp_path):
    bad = tmp_path / "binary.toml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    assert_one_line_error(run_cli("demo", "--scenario", bad, "--out", tmp_path / "r"), "binary.toml")
    assert_one_line_error(
        run_cli("demo", "--scenario", tmp_path / "missing.toml", "--out", tmp_path / "r"), "missing.toml"
    )


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--particles", "0"], "--particles"),
        (["--particles", "-5"], "--particles"),
        (["--seed", "-1"], "--seed"),
        (["--seed", "abc"], "--seed"),
        (["--engine", "magic"], "magic"),
        (["--scenario", "no-such-scenario"], "no-such-scenario"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, args, needle):
    assert_one_line_error(run_cli("demo", *args, "--out", tmp_path / "r"), needle)


def test_existing_run_directory_is_never_overwritten(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    keep = out / "precious.txt"
    keep.write_text("do not lose me")
    proc = run_cli("demo", "--out", out)
    assert_one_line_error(proc, "--force")
    assert keep.read_text() == "do not lose me"


def test_report_on_missing_or_corrupt_run_dir(tmp_path):
    assert_one_line_error(run_cli("report", tmp_path / "nope"), "nope")
    corrupt = tmp_path / "corrupt"
    corrupt.mkdir()
    (corrupt / "summary.json").write_text("{ not json")
    (corrupt / "scenario.toml").write_text(PAPER)
    assert_one_line_error(run_cli("report", corrupt), "summary.json")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--scenario", "unknown-size"], "pose-only"),
        (["--engines", "pf-bayes,warp"], "warp"),
        (["--replicates", "1"], "--replicates"),
        (["--seeds", "-2"], "--seeds"),
        (["--force", "--resume"], "--resume"),
    ],
)
def test_bad_compare_options_are_one_line_errors(tmp_path, args, needle):
    assert_one_line_error(run_cli("compare", *args, "--out", tmp_path / "r"), needle)
    assert not (tmp_path / "r").exists()
