"""Scenario files: round trips, the paper defaults, and errors that name the offending field."""

import math

import numpy as np
import pytest

from probgrasp.models import MeasurementError, Observations, Scenario, ScenarioError, load_scenario
from probgrasp.models.scenario import builtin_scenarios

SHIPPED = ("paper", "tolerance", "precise-sensor", "precise-2e-3", "three-directions", "student-t",
           "logistic-plateau", "unknown-size")


def test_every_shipped_scenario_is_there():
    assert set(SHIPPED) <= set(builtin_scenarios())


@pytest.mark.parametrize("name", sorted(builtin_scenarios()))
def test_round_trip_through_toml(name, tmp_path):
    sc = load_scenario(name)
    assert sc.name == name
    assert Scenario.from_toml(sc.to_toml()) == sc
    sc.save(tmp_path / "s.toml")
    assert load_scenario(tmp_path / "s.toml") == sc
    assert hash(sc) == hash(Scenario.from_toml(sc.to_toml()))  # hashable: usable as static config


def test_paper_file_equals_defaults_but_the_papers_outcome_model():
    # the defaults are the paper's numbers with the tolerance outcome of a real gripper
    tolerance = load_scenario("tolerance")
    assert tolerance.replace(name="paper", description=Scenario().description) == Scenario()
    assert load_scenario("paper") == Scenario().replace(**{"stability.outcome": "soft"})


def test_a_file_written_before_the_outcome_field_means_the_papers_soft_score():
    data = load_scenario("tolerance").to_dict()
    del data["stability"]["outcome"], data["stability"]["slip"]
    sc = Scenario.from_dict(data, partial=False)
    assert sc.stability.outcome == "soft" and sc.stability.slip == Scenario().stability.slip


def test_variants_differ_from_paper_only_where_they_say():
    base = load_scenario("paper").to_dict()
    diffs = {
        "tolerance": {("stability", "outcome")},
        "precise-sensor": {("sensor", "noise_sd")},
        "precise-2e-3": {("sensor", "noise_sd")},
        "three-directions": {("offline_grasps",)},
        "student-t": {("model",)},
        "logistic-plateau": {("stability", "outcome")},
        "unknown-size": {("model",)},
    }
    for name, allowed in diffs.items():
        d = load_scenario(name).to_dict()
        changed = set()
        for k, v in d.items():
            if isinstance(v, dict):
                changed |= {(k, kk) for kk, vv in v.items() if vv != base[k][kk]}
            elif k not in ("name", "description") and v != base[k]:
                changed.add((k,))
        assert changed == allowed, name


def test_replace_and_derived_objects():
    sc = Scenario().replace(**{"sensor.noise_sd": 0.01, "gripper.finger_width": 1.5})
    assert sc.sensor.noise_sd == 0.01 and sc.gripper_model.finger_width == 1.5
    assert sc.sigma_2 == pytest.approx(tuple(0.2 * s for s in sc.prior.sigma_init))
    poly = Scenario().replace(**{"object.shape": "polygon", "object.vertices": [[1, 0], [0, 1], [-1, 0]]})
    assert len(poly.shape.points) == 3
    with pytest.raises(ScenarioError, match=r"^sensor\.nosie_sd: unknown field"):
        Scenario().replace(**{"sensor.nosie_sd": 0.01})


def _toml_with(section, key, value_toml):
    """The paper's TOML text with one value replaced (textually, as a user would edit it)."""
    lines = builtin_scenarios()["paper"].read_text().splitlines()
    out, current = [], None
    for line in lines:
        if line.startswith("["):
            current = line.strip("[]")
        if current == section and line.split("=")[0].strip() == key:
            line = f"{key} = {value_toml}"
        out.append(line)
    return "\n".join(out) + "\n"


@pytest.mark.parametrize(
    ("section", "key", "value", "field"),
    [
        ("sensor", "noise_sd", "-0.05", "sensor.noise_sd"),  # negative sigma
        ("prior", "sigma_init", "[0.3, -0.3, 6.0]", "prior.sigma_init"),
        ("sensor", "noise_sd", "nan", "sensor.noise_sd"),  # NaN
        ("stability", "widths", "[0.5, inf, 6.0]", "stability.widths"),
        ("gripper", "max_opening", '"wide"', "gripper.max_opening"),  # wrong type
        ("filter", "n_particles", "20.5", "filter.n_particles"),
        ("filter", "n_particles", "0", "filter.n_particles"),
        ("loop", "max_attempts", "true", "loop.max_attempts"),
        ("object", "true_pose", "[0.0, -0.3]", "object.true_pose"),  # wrong length
        ("prior", "mean", "[[0.0, 0.0], 0.0, 0.0]", "prior.mean"),
        ("sensor", "contact_error", "1.0", "sensor.contact_error"),
        ("filter", "resampler", '"bogus"', "filter.resampler"),
        ("object", "shape", '"circle"', "object.shape"),
    ],
)
def test_invalid_values_name_the_field(section, key, value, field):
    with pytest.raises(ScenarioError, match=rf"^{field.replace('.', r'\.')}"):
        Scenario.from_toml(_toml_with(section, key, value))


def test_unknown_model_and_keys():
    text = Scenario().to_toml().replace('model = "paper"', 'model = "no-such-model"')
    with pytest.raises(ScenarioError, match=r"^model: unknown model 'no-such-model'"):
        Scenario.from_toml(text)
    with pytest.raises(ScenarioError, match=r"^sensor\.noise: unknown field"):
        Scenario.from_toml(Scenario().to_toml().replace("noise_sd =", "noise ="))
    with pytest.raises(ScenarioError, match=r"^colour: unknown field"):
        Scenario.from_toml('colour = "red"\n' + Scenario().to_toml())
    with pytest.raises(ScenarioError, match=r"^gripper: expected a table"):
        Scenario.from_dict({"gripper": 3})


def test_polygon_and_grasp_lists():
    def poly(vertices):
        return Scenario().replace(**{"object.shape": "polygon", "object.vertices": vertices})

    with pytest.raises(ScenarioError, match=r"^object\.vertices: a polygon needs at least 3"):
        poly([[0, 0], [1, 0]])
    with pytest.raises(ScenarioError, match=r"^object\.vertices\[1\]: expected \[x, y\]"):
        poly([[0, 0], [1, 0, 2], [0, 1]])
    with pytest.raises(ScenarioError, match=r"^object\.vertices: .*convex"):
        poly([[0, 0], [2, 0], [1, 0.0], [1, 1]])
    with pytest.raises(ScenarioError, match=r"^offline_grasps\[0\]: expected \[x, y, theta\]"):
        Scenario().replace(offline_grasps=[[0.0, 0.0]])
    with pytest.raises(ScenarioError, match=r"^offline_grasps\[0\]"):
        Scenario().replace(offline_grasps=[1.0, 2.0, 3.0])


def test_unreadable_and_truncated_files(tmp_path):
    text = Scenario().to_toml()
    # cut inside a value: not TOML any more
    cut = text[: text.index("noise_sd = ") + len("noise_sd = 0.")]
    (tmp_path / "cut.toml").write_text(cut)
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(tmp_path / "cut.toml")
    # cut at a line boundary: valid TOML, but the first missing field is named
    lines = text.splitlines(keepends=True)
    at = next(i for i, ln in enumerate(lines) if ln.startswith("contact_error"))
    (tmp_path / "short.toml").write_text("".join(lines[:at]))
    with pytest.raises(ScenarioError, match=r"^sensor\.contact_error: missing"):
        load_scenario(tmp_path / "short.toml")
    # partial files are allowed only when asked for
    assert Scenario.from_toml('[sensor]\nnoise_sd = 0.02\n', partial=True).sensor.noise_sd == 0.02
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match="cannot read|not valid TOML"):
        load_scenario(tmp_path / "bin.toml")
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match="unknown name 'nope'"):
        load_scenario("nope")
    (tmp_path / "dir.toml").mkdir()
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "dir.toml")


# --- Observations at the Python boundary ----------------------------------------------------


def test_observations_append_validates():
    obs = Observations.empty(3)
    ok = obs.append([0, 0, 0], [1.0, 1.5], [True, True])
    assert int(ok.count) == 1 and bool(ok.mask[0]) and not bool(ok.mask[1])
    bad = [
        (([0, 0], [1.0, 1.0], [1, 1]), "grasp"),
        (([0, 0, 0], [1.0], [1, 1]), "distance"),
        (([0, 0, 0], [1.0, 1.0], [1, 1, 1]), "touched"),
        (([0, 0, math.nan], [1.0, 1.0], [1, 1]), "grasp"),
        (([0, 0, 0], [math.nan, 1.0], [1, 1]), "distance"),
        (([0, 0, 0], [math.inf, 1.0], [1, 1]), "distance"),
        (([0, 0, 0], [-0.1, 1.0], [1, 1]), "distance"),
        (([0, 0, 0], [1.0, 1.0], [2, 0]), "touched"),
    ]
    for args, field in bad:
        with pytest.raises(MeasurementError, match=rf"^{field}:"):
            obs.append(*args)
    full = ok.append([0, 0, 0], [1, 1], [1, 1]).append([0, 0, 0], [1, 1], [1, 1])
    with pytest.raises(MeasurementError, match="buffer full"):
        full.append([0, 0, 0], [1, 1], [1, 1])


def test_observations_views():
    obs = Observations.from_arrays(np.zeros((2, 3)), [[1, 1], [0, 2]], [[1, 1], [0, 1]], capacity=4)
    assert obs.capacity == 4 and int(obs.count) == 2
    np.testing.assert_array_equal(obs.upto(1).mask, [True, False, False, False])
    np.testing.assert_array_equal(obs.only(1).mask, [False, True, False, False])
    s = obs.with_outcome(1, True)
    np.testing.assert_array_equal(s.outcome_mask, [False, True, False, False])
    with pytest.raises(MeasurementError, match="exceed the capacity"):
        Observations.from_arrays(np.zeros((3, 3)), np.ones((3, 2)), np.ones((3, 2)), capacity=2)


def test_ragged_and_non_numeric_measurements_name_the_field():
    with pytest.raises(MeasurementError, match=r"^distance:"):
        Observations.from_arrays([[0, 0, 0], [0, 0, 0]], [[1, 1], [1.0]], [[1, 1], [1, 1]], capacity=3)
    with pytest.raises(MeasurementError, match=r"^distance:"):
        Observations.empty(3).append([0, 0, 0], ["a", "b"], [1, 1])
    with pytest.raises(MeasurementError, match=r"^touched:"):
        Observations.empty(3).append([0, 0, 0], [1, 1], ["yes", "no"])
    with pytest.raises(MeasurementError, match="one row per attempt"):
        Observations.from_arrays([[0, 0, 0]], [[1, 1], [1, 1]], [[1, 1]], capacity=3)


# --- physically impossible scenarios ------------------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "field", "why"),
    [
        ({"object.length": 1e30}, "object.length", "<= 1000"),
        ({"object.width": 5e3}, "object.width", "<= 1000"),
        ({"gripper.finger_width": 1e4}, "gripper.finger_width", "<= 1000"),
        ({"gripper.max_opening": 1e6}, "gripper.max_opening", "<= 1000"),
        ({"object.true_pose": [1e30, 0.0, 0.0]}, "object.true_pose", "<= 1000"),
        ({"prior.mean": [0.0, -2e3, 0.0]}, "prior.mean", "<= 1000"),
        # every finger starts inside (or on) the 6 x 2 rectangle: circumradius 3.162
        ({"gripper.max_opening": 3.0}, "gripper.max_opening", "circumradius"),
        ({"gripper.max_opening": 0.5 * math.hypot(6.0, 2.0)}, "gripper.max_opening", "circumradius"),
        ({"object.length": 8.0}, "gripper.max_opening", "circumradius"),
        ({"object.shape": "polygon", "object.vertices": [[5, 0], [0, 1], [-1, 0]]},
         "gripper.max_opening", "circumradius"),
        ({"object.shape": "polygon", "object.vertices": [[2e3, 0], [0, 1], [-1, 0]]},
         "object.vertices", "<= 1000"),
        ({"filter.n_particles": 1}, "filter.n_particles", ">= 2"),
        ({"smc.n_particles": 1}, "smc.n_particles", ">= 2"),
        # beyond what a compiled program takes (int32 counts, int64 seeds): refused here, not
        # met as an OverflowError inside JAX
        ({"filter.n_particles": 2**31}, "filter.n_particles", "<= 2147483647"),
        ({"filter.rejuvenation_steps": 2**40}, "filter.rejuvenation_steps", "<= 2147483647"),
        ({"seed": 2**63}, "seed", "<= 9223372036854775807"),
        ({"seed": -1}, "seed", ">= 0"),
    ],
)
def test_physically_impossible_values_name_the_field(changes, field, why):
    with pytest.raises(ScenarioError, match=rf"^{field.replace('.', r'\.')}:.*{why}"):
        Scenario().replace(**changes)


def test_max_opening_just_above_the_circumradius_is_valid():
    r = 0.5 * math.hypot(6.0, 2.0)
    assert Scenario().replace(**{"gripper.max_opening": r * 1.001}).gripper.max_opening > r
    poly = Scenario().replace(**{"object.shape": "polygon", "object.vertices": [[3.9, 0], [0, 1], [-1, 0]]})
    assert poly.gripper.max_opening == 4.0


def test_shipped_scenarios_and_the_example_are_valid():
    from pathlib import Path

    example = Path(__file__).resolve().parents[1] / "examples" / "finger-bias.toml"
    for path in [*builtin_scenarios().values(), example]:
        text = path.read_text()
        if "finger-bias" in path.name:  # its model comes from the plugin; the values are what matter
            text = text.replace('model = "finger-bias"', 'model = "paper"')
        Scenario.from_toml(text)
