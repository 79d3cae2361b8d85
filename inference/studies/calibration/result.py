"""The result of an SBC run (:class:`SBCResult`): ranks, per-site verdicts, per-chain mode
masses, and its JSON form (``sbc.json``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from probgrasp.inference.studies.calibration.uniformity import (
    MULTIPLE_TESTING,
    MULTIPLE_TESTING_TEXT,
    POWER_SD_FACTOR,
    POWER_TARGET,
    rank_histogram,
)

__all__ = ["SBCResult", "MODE_SITE", "MODE_SPREAD_MAX", "MODE_DISAGREEMENT_SHARE_MAX"]

#: Per-chain mode masses: spread above which a replication's chains disagree, and the share of
#: disagreeing replications above which the run is flagged.
MODE_SITE = "theta0"
MODE_SPREAD_MAX = 0.5
MODE_DISAGREEMENT_SHARE_MAX = 0.1


# --- result ----------------------------------------------------------------------------------


@dataclass
class SBCResult:
    """Ranks of the true values, the per-site verdicts and the per-chain mode masses.

    ``ranks[r, s]`` is the rank (in ``0..num_draws``) of the true value of ``sites[s]`` among
    the ``num_draws`` posterior draws of replication ``r``.  ``verdicts[site]`` is
    ``"calibrated"``, ``"inconclusive"`` (not rejected, but ``R < min_replications``) or
    ``"MISCALIBRATED"`` (rejected by Holm's rule at ``alpha``); ``passed[site]`` is "not
    rejected".  ``chain_mode_mass[r, c]`` is the mass of ``theta0 > 0`` in chain ``c`` of
    replication ``r`` (``None`` for a model without ``theta0``).
    """

    engine: str
    scenario: str
    model: str
    sites: tuple
    grasps: tuple
    replications: int
    num_draws: int
    ranks: np.ndarray  # (R, S) int
    alpha: float  # family-wise level of the verdict (Holm over the sites)
    p_values: dict  # site -> Monte Carlo p-value of the simultaneous ECDF test (unadjusted)
    passed: dict  # site -> bool: not rejected (Holm-adjusted p-value > alpha)
    chi2_p: dict  # site -> chi-square p-value on binned ranks (reported, not the verdict)
    gamma: float  # per-point level of the simultaneous band
    collapsed: int  # replications whose final belief reported weight collapse
    mean_ess: float  # mean Kish ESS of the final beliefs (pooled over chains)
    simulator: str
    draws: str
    seed: int
    wall_s: float
    null_sims: int = 5000
    notes: list = field(default_factory=list)
    p_adjusted: dict = field(default_factory=dict)  # site -> Holm-adjusted ECDF p-value
    chi2_p_adjusted: dict = field(default_factory=dict)  # site -> Holm-adjusted chi-square p-value
    verdicts: dict = field(default_factory=dict)  # site -> calibrated / inconclusive / MISCALIBRATED
    multiple_testing: str = MULTIPLE_TESTING
    min_replications: int | None = None  # None: the test cannot reach the power target here
    power: float = float("nan")  # power of this R against every sd times POWER_SD_FACTOR
    chain_mode_mass: np.ndarray | None = None  # (R, C) mass of theta0 > 0 per chain
    mode_disagreement_share: float | None = None  # share of replications whose chains disagree

    @property
    def mode_disagreement(self) -> bool:
        """More than ``MODE_DISAGREEMENT_SHARE_MAX`` of the replications have disagreeing chains."""
        share = self.mode_disagreement_share
        return share is not None and share > MODE_DISAGREEMENT_SHARE_MAX

    @property
    def verdict(self) -> str:
        """The run's verdict: any site rejected -> MISCALIBRATED; too few replications or
        disagreeing chains -> inconclusive; else calibrated."""
        values = set(self.verdicts.values())
        if "MISCALIBRATED" in values:
            return "MISCALIBRATED"
        if "inconclusive" in values or self.mode_disagreement:
            return "inconclusive"
        return "calibrated"

    @property
    def verdict_reasons(self) -> list[str]:
        """Why the run's verdict is what it is (empty for "calibrated")."""
        out = []
        failed = [s for s in self.sites if self.verdicts.get(s) == "MISCALIBRATED"]
        if failed:
            out.append(f"rejected by {MULTIPLE_TESTING_TEXT} at alpha = {self.alpha:g}: "
                       + ", ".join(failed))
        if "inconclusive" in self.verdicts.values():
            out.append("the test never reaches the power target at these settings"
                       if self.min_replications is None else
                       f"R = {self.replications} < {self.min_replications} replications "
                       f"(power {self.power:.2f} < {POWER_TARGET:g} against every sd times "
                       f"{POWER_SD_FACTOR:g})")
        if self.mode_disagreement:
            out.append(f"chains disagree on the {MODE_SITE} mode in "
                       f"{self.mode_disagreement_share:.0%} of the replications")
        return out

    @property
    def all_passed(self) -> bool:
        """Every site calibrated (with the power target met) and the chains agree."""
        return self.verdict == "calibrated"

    def to_dict(self) -> dict:
        """JSON-serialisable dict (ranks as nested lists; histogram data included for plots)."""
        hist = {s: rank_histogram(self.ranks[:, i], self.num_draws) for i, s in enumerate(self.sites)}
        cmm = self.chain_mode_mass
        return {
            "kind": "sbc",
            "engine": self.engine,
            "scenario": self.scenario,
            "model": self.model,
            "sites": list(self.sites),
            "grasps": [list(map(float, g)) for g in self.grasps],
            "replications": int(self.replications),
            "num_draws": int(self.num_draws),
            "ranks": np.asarray(self.ranks, int).tolist(),
            "alpha": float(self.alpha),
            "verdict": self.verdict,
            "verdict_reasons": self.verdict_reasons,
            "verdicts": dict(self.verdicts),
            "p_values": {k: float(v) for k, v in self.p_values.items()},
            "p_adjusted": {k: float(v) for k, v in self.p_adjusted.items()},
            "passed": {k: bool(v) for k, v in self.passed.items()},
            "all_passed": bool(self.all_passed),
            "chi2_p": {k: float(v) for k, v in self.chi2_p.items()},
            "chi2_p_adjusted": {k: float(v) for k, v in self.chi2_p_adjusted.items()},
            "multiple_testing": {
                "method": self.multiple_testing, "over": "sites", "alpha": float(self.alpha),
                "applies_to": "the ECDF p-values (the verdict); the chi-square ones are adjusted "
                              "the same way but reported only",
                "rule": f"{MULTIPLE_TESTING_TEXT} at alpha = {float(self.alpha):g}: a site is "
                        "MISCALIBRATED iff its adjusted ECDF p-value <= alpha",
            },
            "power": {
                "target": POWER_TARGET, "sd_factor": POWER_SD_FACTOR,
                "min_replications": self.min_replications,
                "at_replications": None if not np.isfinite(self.power) else float(self.power),
                "rule": f"not rejected and R < min_replications -> inconclusive; min_replications "
                        f"is the smallest R at which a belief with every sd times "
                        f"{POWER_SD_FACTOR:g} is rejected with probability >= {POWER_TARGET:g}",
            },
            "chain_mode_mass": None if cmm is None else np.asarray(cmm, float).tolist(),
            "mode_disagreement_share": (None if self.mode_disagreement_share is None
                                        else float(self.mode_disagreement_share)),
            "mode_disagreement": bool(self.mode_disagreement),
            "mode_rule": {
                "site": MODE_SITE, "spread_max": MODE_SPREAD_MAX,
                "share_max": MODE_DISAGREEMENT_SHARE_MAX,
                "rule": f"chains disagree in a replication when max - min of their masses of "
                        f"{MODE_SITE} > 0 exceeds {MODE_SPREAD_MAX:g}; flagged when more than "
                        f"{MODE_DISAGREEMENT_SHARE_MAX:.0%} of the replications disagree",
            },
            "gamma": float(self.gamma),
            "collapsed": int(self.collapsed),
            "mean_ess": float(self.mean_ess),
            "simulator": self.simulator,
            "draws": self.draws,
            "seed": int(self.seed),
            "wall_s": float(self.wall_s),
            "null_sims": int(self.null_sims),
            "notes": list(self.notes),
            "histograms": {
                s: {"edges": h[0].tolist(), "counts": h[1].tolist(), "expected": float(h[2])}
                for s, h in hist.items()
            },
        }

    @classmethod
    def from_dict(cls, data: dict) -> SBCResult:
        """The inverse of :meth:`to_dict`."""
        sites = tuple(data["sites"])
        r = int(data["replications"])
        power = data["power"]
        verdicts = dict(data["verdicts"])
        min_r = power["min_replications"]
        cmm = data["chain_mode_mass"]
        at_r = power["at_replications"]
        return cls(
            engine=data["engine"], scenario=data["scenario"], model=data["model"],
            sites=sites, grasps=tuple(tuple(g) for g in data["grasps"]),
            replications=r, num_draws=int(data["num_draws"]),
            ranks=np.asarray(data["ranks"], int).reshape(-1, len(sites)),
            alpha=float(data["alpha"]), p_values=dict(data["p_values"]),
            passed={s: verdicts[s] != "MISCALIBRATED" for s in sites},
            chi2_p=dict(data["chi2_p"]), gamma=float(data["gamma"]), collapsed=int(data["collapsed"]),
            mean_ess=float(data["mean_ess"]), simulator=data["simulator"], draws=data["draws"],
            seed=int(data["seed"]), wall_s=float(data["wall_s"]),
            null_sims=int(data["null_sims"]), notes=list(data["notes"]),
            p_adjusted=dict(data["p_adjusted"]), chi2_p_adjusted=dict(data["chi2_p_adjusted"]),
            verdicts=verdicts, multiple_testing=data["multiple_testing"]["method"],
            min_replications=None if min_r is None else int(min_r),
            power=float("nan") if at_r is None else float(at_r),
            chain_mode_mass=None if cmm is None else np.asarray(cmm, float).reshape(r, -1),
            mode_disagreement_share=data["mode_disagreement_share"],
        )
