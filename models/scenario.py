"""The scenario: every number of one experiment, frozen, validated, TOML round-trippable.

A scenario is a tree of frozen dataclasses (hashable, so it can be closed over by ``jit`` as
static configuration).  ``Scenario.from_toml`` / ``to_toml`` read and write it; every value is
checked at load time and a :class:`ScenarioError` names the offending field
(``sensor.noise_sd``), so nothing invalid reaches the numerics.

Numbers the paper gives are used as given; the others are our choices, each documented in the
field's ``doc`` metadata and in ``scenarios/paper.toml`` (see ``PAPER_NOTES``).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from probgrasp.sim.kinds import OUTCOMES

__all__ = [
    "ScenarioError",
    "STOP_RULES",
    "PARTICLE_FIELDS",
    "PLANNER_KINDS",
    "Scenario",
    "ObjectSpec",
    "GripperSpec",
    "PriorSpec",
    "SensorSpec",
    "StabilitySpec",
    "FilterSpec",
    "PlannerSpec",
    "LoopSpec",
    "SMCSpec",
    "NUTSSpec",
    "builtin_scenarios",
    "declared_outcome",
    "load_scenario",
]


class ScenarioError(ValueError):
    """An invalid scenario value; the message starts with the dotted field name."""


# Bound on every length and position (object sides, finger width and opening, polygon vertices,
# pose coordinates), in the scenario's length unit (the paper's rectangle is 6 x 2).  Nothing
# physical is this large, and float32 contact geometry (the engines' precision) loses the
# paper's ~0.05 noise scale long before 1e30: a size beyond it is a typo, not an experiment.
MAX_LENGTH = 1e3
# A count (particles, steps, draws) sizes JAX arrays and is passed to their programs as int32;
# a seed is a NumPy int64 (the PRNG key, the run's attributes).  Beyond these an integer is
# refused here, not met as an overflow inside a compiled program.
MAX_COUNT = 2**31 - 1
MAX_SEED = 2**63 - 1


_DEFAULT = object()


def _f(default, *, check=None, doc="", n=None, optional=False, missing=_DEFAULT):
    """A scenario field with a validity check (``pos``, ``nonneg``, ``prob``, ``int>=1`` ...).

    ``optional``: a field added after scenario files were written; a file without it loads
    ``missing`` (default: the field's default), the value that keeps the behaviour the file was
    written for, instead of failing as truncated.
    """
    factory = (lambda: default) if isinstance(default, tuple) else None
    kw = {"default_factory": factory} if factory else {"default": default}
    return field(metadata={"check": check, "doc": doc, "n": n, "optional": optional,
                           "missing": missing}, **kw)


@dataclass(frozen=True)
class ObjectSpec:
    shape: str = _f("rectangle", check=("rectangle", "polygon"), doc="object shape kind")
    length: float = _f(6.0, check="length", doc="rectangle side along the object x axis (paper)")
    width: float = _f(2.0, check="length", doc="rectangle side along the object y axis (paper)")
    vertices: tuple = _f((), check="coord", doc="polygon vertices [[x, y], ...] (shape = 'polygon' "
                         "only)")
    true_pose: tuple = _f(
        (0.0, -0.3, -15.0), check="pose", n=3,
        doc="true (x0, y0, theta0_deg) of the object (paper Sec. IV-2)",
    )


@dataclass(frozen=True)
class GripperSpec:
    finger_width: float = _f(
        2.0, check="length", doc="finger width l_finger; not given by the paper. d1 + d2 reads |phi| "
        "through w|tan phi|: 2.0 puts the two theta0 modes after the first grasp near +-15 (with "
        "1.0 the prior pulled them to ~+-10)"
    )
    max_opening: float = _f(
        4.0, check="length", doc="finger start distance from the centre; not given by the paper. "
        "Must exceed the object's circumradius (the rectangle's half-diagonal, 3.16) so that a "
        "grasp centred on the object does not start with the fingers inside it"
    )


@dataclass(frozen=True)
class PriorSpec:
    mean: tuple = _f((0.0, 0.0, 0.0), check="pose", n=3,
                     doc="prior mean of the object pose (nominal frame)")
    sigma_init: tuple = _f((0.3, 0.3, 6.0), check="pos", n=3, doc="prior sd per axis (paper)")
    size_sd: tuple = _f(
        (0.3, 0.2), check="pos", n=2, doc="prior sd of (length, width), unknown-size model only"
    )


@dataclass(frozen=True)
class SensorSpec:
    noise_sd: float = _f(
        0.05, check="pos", doc="sd of the contact-distance noise (Fig. 3a; not given by the "
        "paper). 0.05 separates the theta0 = 0 and |theta0| = 15 hypotheses by ~8 sd in d1 + d2"
    )
    contact_error: float = _f(
        0.01, check="prob_open", doc="probability that the touch flag is wrong (a contact "
        "reported as a miss or vice versa); keeps every likelihood finite"
    )
    student_df: float = _f(4.0, check="pos", doc="degrees of freedom, Student-t model only")


# the names a scenario accepts; inference/planning.py implements one of each
# the fields one particle count sets (--particles, a served session's "particles"): every
# sampling engine's population
PARTICLE_FIELDS = ("filter.n_particles", "smc.n_particles")
STOP_RULES = ("threshold", "decision")
PLANNER_KINDS = ("paper", "info-gain", "lookahead")


@dataclass(frozen=True)
class StabilitySpec:
    outcome: str = _f(
        "tolerance", check=OUTCOMES, optional=True, missing="soft",
        doc="the one outcome model P(S|G,O) that the model, planner, stop rule and simulator's "
        "truth share (sim/outcome.py): 'tolerance' (default: the lift holds inside the tolerance "
        "ellipsoid, with slip probability `slip`), 'soft' (the paper's Fig. 3b bump, a lift a "
        "coin of that probability), 'plateau' (logistic edges of softness `softness`). A file "
        "written before this field existed meant 'soft'"
    )
    widths: tuple = _f(
        (0.5, 0.15, 6.0), check="pos", n=3, doc="per-axis scale w of P(S|G,O): the soft bump's sd "
        "prod exp(-r^2/2w^2) (Fig. 3b; not given by the paper); the tolerance ellipsoid is its "
        "half-maximum (r = 1.177 w per axis); the plateau's half-widths. Wide in x (x0 cannot be "
        "observed), narrow in y and theta so the first, uncorrected grasp is unstable"
    )
    slip: float = _f(0.02, check="prob_open", optional=True,
                     doc="tolerance outcome only: probability that a lift goes the other way "
                     "than the tolerance region says (a slip inside, a lucky hold outside)")
    softness: tuple = _f(
        (0.1, 0.03, 1.5), check="pos", n=3, doc="plateau outcome only: edge softness"
    )
    threshold: float = _f(0.5, check="prob_open", doc="stop when P(S) exceeds this (paper)")
    stop: str = _f("threshold", check=STOP_RULES, optional=True,
                   doc="stop rule: 'threshold' (paper: P(S) > threshold) or 'decision' (lift when "
                   "its expected value is positive and beats one more attempt; inference/planning.py)")
    reward: float = _f(1.0, check="pos", optional=True, doc="decision stop: value of a stable lift")
    cost_fail: float = _f(1.0, check="pos", optional=True, doc="decision stop: cost of a failed lift")
    cost_attempt: float = _f(0.05, check="nonneg", optional=True,
                             doc="decision stop: cost of one more grasp attempt")


@dataclass(frozen=True)
class FilterSpec:
    n_particles: int = _f(2000, check="int>=2", doc="particles of the object belief O1 (>= 2: "
                          "one particle cannot be resampled)")
    sigma_1: tuple = _f((0.02, 0.02, 2.0), check="pos", n=3, doc="Alg. 1 jitter sd (paper)")
    resampler: str = _f(
        "systematic", check=("systematic", "stratified", "multinomial", "residual"),
        doc="resampling scheme",
    )
    ess_threshold: float = _f(0.5, check="prob", doc="Bayes mode: resample when ESS < this * N")
    max_iterations: int = _f(20, check="int>=1", doc="Alg. 1 inner loop cap")
    convergence_tol: float = _f(
        0.1, check="pos", doc="Alg. 1 converged when the mean moves < tol * sigma_1 per axis"
    )
    rejuvenation_steps: int = _f(5, check="int>=0", doc="Bayes mode: MCMC moves per update")


@dataclass(frozen=True)
class PlannerSpec:
    n_particles: int = _f(500, check="int>=1", doc="particles of the motion set G1 (Alg. 2)")
    spread: float = _f(5.0, check="pos",
                       doc="G1 ~ N(belief mean, spread * max(sigma_O, sigma_2)^2) (paper: 5)")
    sigma_2_factor: float = _f(0.2, check="pos", doc="sigma_2 = factor * sigma_init (paper)")
    max_iterations: int = _f(20, check="int>=1", doc="Alg. 2 loop cap")
    convergence_tol: float = _f(1e-3, check="pos", doc="Alg. 2 stops when best P(S) gains < tol")
    kind: str = _f("paper", check=PLANNER_KINDS, optional=True,
                   doc="planner: 'paper' (Alg. 2, max P(S)), 'info-gain' (P(S) + info_weight * "
                   "expected information gain), 'lookahead' (two-step; inference/planning.py)")
    n_candidates: int = _f(32, check="int>=2", optional=True,
                           doc="info-gain/lookahead: candidate grasps (Alg. 2's best + G1 draws)")
    n_touches: int = _f(8, check="int>=1", optional=True,
                        doc="info-gain/lookahead: posterior-predictive touches per candidate")
    belief_particles: int = _f(256, check="int>=2", optional=True,
                               doc="info-gain/lookahead: belief particles resampled for the predictive terms")
    info_weight: float = _f(0.25, check="nonneg", optional=True,
                            doc="info-gain: score = P(S) + info_weight * EIG (nats)")


@dataclass(frozen=True)
class LoopSpec:
    max_attempts: int = _f(6, check="int>=1", doc="attempt cap of the closed loop (Fig. 2)")


@dataclass(frozen=True)
class SMCSpec:
    n_particles: int = _f(2000, check="int>=2", doc="tempered SMC population (>= 2)")
    mcmc_steps: int = _f(1, check="int>=1", doc="moves per tempering step (imh: an independent and a "
                         "random-walk move each; rmh: random-walk moves)")
    target_ess: float = _f(0.5, check="prob_open", doc="adaptive tempering: ESS kept per step")
    target_acceptance: float = _f(0.3, check="prob_open", doc="proposal scale adaptation target")
    kernel: str = _f("imh", check=("imh", "rmh", "hmc"), doc="inner MCMC kernel")


@dataclass(frozen=True)
class NUTSSpec:
    chains: int = _f(4, check="int>=1", doc="chains, run in parallel on the host devices")
    warmup: int = _f(500, check="int>=1", doc="warm-up iterations per chain")
    samples: int = _f(500, check="int>=1", doc="kept draws per chain")
    target_accept: float = _f(0.8, check="prob_open", doc="dual-averaging target")


@dataclass(frozen=True)
class Scenario:
    """All numbers of one experiment.

    ``Scenario()`` holds the paper's numbers with the default outcome model of a real gripper
    (``stability.outcome = "tolerance"``, the shipped ``tolerance`` scenario);
    ``load_scenario("paper")`` is the paper's scenario, with its soft score.
    """

    name: str = _f("paper", doc="scenario name")
    description: str = _f(
        "The paper's Section IV demonstration: a 6 x 2 rectangle at (0, -0.3, -15).",
        doc="free text",
    )
    model: str = _f("paper", doc="name of the grasp model in models.registry")
    seed: int = _f(0, check="seed", doc="root PRNG seed")
    offline_grasps: tuple = _f(
        (), doc="fixed grasp sequence [[x, y, theta], ...] for offline comparisons"
    )
    object: ObjectSpec = field(default_factory=ObjectSpec)
    gripper: GripperSpec = field(default_factory=GripperSpec)
    prior: PriorSpec = field(default_factory=PriorSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    stability: StabilitySpec = field(default_factory=StabilitySpec)
    filter: FilterSpec = field(default_factory=FilterSpec)
    planner: PlannerSpec = field(default_factory=PlannerSpec)
    loop: LoopSpec = field(default_factory=LoopSpec)
    smc: SMCSpec = field(default_factory=SMCSpec)
    nuts: NUTSSpec = field(default_factory=NUTSSpec)

    def __post_init__(self):
        _validate(self, "")
        for i, v in enumerate(self.object.vertices):
            if not isinstance(v, tuple) or len(v) != 2:
                raise ScenarioError(f"object.vertices[{i}]: expected [x, y], got {v!r}")
        if self.object.shape == "polygon":
            if len(self.object.vertices) < 3:
                raise ScenarioError("object.vertices: a polygon needs at least 3 vertices")
            from probgrasp.sim.polygon import convex_vertices  # light: no JAX on a refusal

            try:
                convex_vertices(self.object.vertices)
            except ValueError as e:
                raise ScenarioError(f"object.vertices: {str(e).split(': ', 1)[-1]}") from None
        from probgrasp.models.registry import available_models

        if self.model not in available_models():
            raise ScenarioError(
                f"model: unknown model {self.model!r}; available: {', '.join(available_models())}"
            )
        for i, g in enumerate(self.offline_grasps):
            if not isinstance(g, tuple) or len(g) != 3:
                raise ScenarioError(f"offline_grasps[{i}]: expected [x, y, theta], got {g!r}")
        # Each finger starts max_opening from the gripper centre c along the closing axis u and
        # the grasp is invalid when d = max (p - c).u over the object exceeds it (architecture.md,
        # sim/contact.py).  For a grasp centred on the object (c at its origin, which the loop
        # plans first) d <= |p| <= R, the circumradius, with equality when u points at the
        # farthest point: max_opening > R is exactly "no centred grasp starts inside the object".
        r = self.circumradius
        if not self.gripper.max_opening > r:
            how = ("0.5 * sqrt(length^2 + width^2)" if self.object.shape == "rectangle"
                   else "the largest |vertex|")
            raise ScenarioError(
                f"gripper.max_opening: must exceed the object's circumradius {how} = {r:.4g}, "
                f"else a grasp centred on the object starts with the fingers inside it; got "
                f"{self.gripper.max_opening!r}"
            )

    # -- derived objects -------------------------------------------------------------
    @property
    def circumradius(self) -> float:
        """Distance from the object frame's origin to the object's farthest point."""
        if self.object.shape == "polygon":
            return max(math.hypot(x, y) for x, y in self.object.vertices)
        return 0.5 * math.hypot(self.object.length, self.object.width)

    @property
    def shape(self):
        """The ``sim`` shape object of this scenario."""
        from probgrasp.sim.shapes import ConvexPolygon, Rectangle

        if self.object.shape == "polygon":
            return ConvexPolygon(self.object.vertices)
        return Rectangle(self.object.length, self.object.width)

    @property
    def gripper_model(self):
        from probgrasp.sim.shapes import ParallelJawGripper

        return ParallelJawGripper(self.gripper.finger_width, self.gripper.max_opening)

    @property
    def sigma_2(self):
        """Alg. 2 jitter ``sigma_2 = 0.2 sigma_init`` (paper)."""
        return tuple(self.planner.sigma_2_factor * s for s in self.prior.sigma_init)

    # -- TOML --------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return _to_plain(self)

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())

    def save(self, path) -> None:
        Path(path).write_text(self.to_toml())

    @classmethod
    def from_dict(cls, data: dict, *, partial: bool = True) -> Scenario:
        """Build from plain data; ``partial=False`` requires every field (no silent defaults)."""
        return _from_plain(cls, data, "", partial)

    @classmethod
    def from_toml(cls, text: str, *, partial: bool = False) -> Scenario:
        """Parse a scenario file.  Every field must be present unless ``partial``: a truncated
        file then fails naming the first missing field instead of loading defaults."""
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(f"scenario file is not valid TOML (truncated?): {e}") from None
        return cls.from_dict(data, partial=partial)

    def replace(self, **changes) -> Scenario:
        """Copy with changes; nested values by dotted name: ``replace(**{"sensor.noise_sd": 0.01})``."""
        data = self.to_dict()
        for key, value in changes.items():
            node = data
            *head, last = key.split(".")
            for h in head:
                if h not in node or not isinstance(node[h], dict):
                    raise ScenarioError(f"{key}: unknown field")
                node = node[h]
            if last not in node:
                raise ScenarioError(f"{key}: unknown field")
            node[last] = value
        return Scenario.from_dict(data)


def _to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj


def _from_plain(cls, data, prefix, partial=True):
    if not isinstance(data, dict):
        raise ScenarioError(f"{prefix.rstrip('.') or 'scenario'}: expected a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ScenarioError(f"{prefix}{key}: unknown field")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if not partial and not f.metadata.get("optional"):
                raise ScenarioError(
                    f"{prefix}{f.name}: missing (a scenario file lists every field; is it truncated? "
                    "start from a copy of models/scenarios/paper.toml)"
                )
            if f.metadata.get("missing", _DEFAULT) is not _DEFAULT:
                kwargs[f.name] = f.metadata["missing"]
            continue
        value, name, hint = data[f.name], prefix + f.name, hints[f.name]
        if dataclasses.is_dataclass(hint):
            kwargs[f.name] = _from_plain(hint, value, name + ".", partial)
        else:
            kwargs[f.name] = _coerce(value, hint, name)
    try:
        return cls(**kwargs)
    except ScenarioError:
        raise
    except (TypeError, ValueError) as e:  # pragma: no cover - defensive
        raise ScenarioError(f"{prefix.rstrip('.')}: {e}") from None


def _coerce(value, hint, name):
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ScenarioError(f"{name}: expected a number, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{name}: expected an integer, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{name}: expected a string, got {value!r}")
        return value
    if hint is tuple:
        if not isinstance(value, list | tuple):
            raise ScenarioError(f"{name}: expected a list, got {value!r}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, list | tuple):
                out.append(tuple(_coerce(x, float, f"{name}[{i}]") for x in v))
            else:
                out.append(_coerce(v, float, f"{name}[{i}]"))
        return tuple(out)
    raise ScenarioError(f"{name}: unsupported type")  # pragma: no cover


def _validate(obj, prefix):
    for f in dataclasses.fields(obj):
        value, name = getattr(obj, f.name), prefix + f.name
        if dataclasses.is_dataclass(value):
            _validate(value, name + ".")
            continue
        meta = f.metadata
        n, check = meta.get("n"), meta.get("check")
        values = value if isinstance(value, tuple) else (value,)
        if isinstance(value, tuple) and n is not None and len(value) != n:
            raise ScenarioError(f"{name}: expected {n} values, got {len(value)}")
        if n is not None and any(isinstance(v, tuple) for v in value):
            raise ScenarioError(f"{name}: expected {n} numbers, got {list(value)!r}")
        if check == "pose":  # (x, y, theta_deg): positions bounded like sizes, theta one turn
            checks = ("coord", "coord", "angle")[: len(values)]
            for v, c in zip(values, checks, strict=True):
                _check_one(v, c, name)
            continue
        for v in values:
            _check_one(v, check, name)


def _check_one(v, check, name):
    if isinstance(v, tuple):
        for x in v:
            _check_one(x, check, name)
        return
    if isinstance(v, float) and not math.isfinite(v):
        raise ScenarioError(f"{name}: must be finite, got {v!r}")
    if check is None:
        return
    if isinstance(check, tuple):
        if v not in check:
            raise ScenarioError(f"{name}: must be one of {', '.join(check)}; got {v!r}")
    elif check == "pos" and not v > 0:
        raise ScenarioError(f"{name}: must be > 0, got {v!r}")
    elif check == "prob" and not 0 <= v <= 1:
        raise ScenarioError(f"{name}: must be in [0, 1], got {v!r}")
    elif check == "prob_open" and not 0 < v < 1:
        raise ScenarioError(f"{name}: must be in (0, 1), got {v!r}")
    elif check in ("int>=0", "int>=1", "int>=2") and not (
            isinstance(v, int) and int(check[-1]) <= v <= MAX_COUNT):
        raise ScenarioError(
            f"{name}: must be an integer >= {check[-1]} and <= {MAX_COUNT} (a count), got {v!r}")
    elif check == "seed" and not (isinstance(v, int) and 0 <= v <= MAX_SEED):
        raise ScenarioError(f"{name}: must be an integer >= 0 and <= {MAX_SEED} (a 64-bit seed), got {v!r}")
    elif check == "length" and not 0 < v <= MAX_LENGTH:
        raise ScenarioError(f"{name}: must be > 0 and <= {MAX_LENGTH:g} (a physical size), got {v!r}")
    elif check == "angle" and not abs(v) <= 360:
        raise ScenarioError(f"{name}: the angle (degrees) must be within +-360, got {v!r}")
    elif check == "coord" and not abs(v) <= MAX_LENGTH:
        raise ScenarioError(f"{name}: a coordinate must have |value| <= {MAX_LENGTH:g}, got {v!r}")
    elif check == "nonneg" and not v >= 0:
        raise ScenarioError(f"{name}: must be >= 0, got {v!r}")


SCENARIO_DIR = Path(__file__).parent / "scenarios"


def declared_outcome(data: dict) -> str:
    """``stability.outcome`` of a scenario's plain data (a parsed TOML) without building it (no
    model lookup): the value a file without the field loads."""
    field_ = next(f for f in dataclasses.fields(StabilitySpec) if f.name == "outcome")
    return (data.get("stability") or {}).get("outcome", field_.metadata["missing"])


def builtin_scenarios() -> dict[str, Path]:
    """Names of the shipped scenario files (``models/scenarios/*.toml``)."""
    return {p.stem: p for p in sorted(SCENARIO_DIR.glob("*.toml"))}


def load_scenario(name_or_path) -> Scenario:
    """A shipped scenario by name (``paper``, ``precise-sensor`` ...) or a TOML file path."""
    if isinstance(name_or_path, Scenario):
        return name_or_path
    builtin = builtin_scenarios()
    key = str(name_or_path)
    path = builtin.get(key, Path(key))
    if key not in builtin and not path.suffix == ".toml" and not path.exists():
        raise ScenarioError(
            f"scenario: unknown name {key!r} (shipped: {', '.join(builtin)}) and no such file"
        )
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ScenarioError(f"scenario: file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ScenarioError(f"scenario: cannot read {path}: {e}") from None
    return Scenario.from_toml(text)
