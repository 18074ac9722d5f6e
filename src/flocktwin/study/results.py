"""Typed results of the phase-3 study; ``StudyResult.to_json()`` is the content of study.json.

Units: KPIs as in ``kpis.json`` (docs/testbed.md, "KPIs"); diagnostics in hours and kWh; MPC
summaries in solves, ms, s and $ (see ``MPCController.slack_summary``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass(frozen=True)
class RunRow:
    """One closed-loop cycle."""

    controller: str
    season: str
    mode: str  # as-built mode: "drawn" or "exact"
    seed: int
    start: str  # placement date, ISO
    days: float  # simulated days [d]
    wall_s: float  # wall time of the cycle [s]
    kpis: dict[str, float]  # the kpis.json keys
    diagnostics: dict[str, float] = field(default_factory=dict)  # heater-capacity hours [h], weekly heat [kWh]
    mpc: dict[str, float] | None = None  # the MPC's solve summary, for the MPC only
    plot: str | None = None  # overview plot file name, for the first seed

    def to_json(self) -> dict[str, object]:
        d = asdict(self)
        return {k: v for k, v in d.items() if v is not None}


@dataclass(frozen=True)
class SeasonAggregate:
    """A controller's cycles of one season and mode, over the seeds."""

    mean: dict[str, float]
    std: dict[str, float]  # sample standard deviation (0 for one seed)
    n: int  # seeds
    diagnostics: dict[str, float] = field(default_factory=dict)  # means over the seeds
    mpc: dict[str, float] | None = None  # means over the seeds

    @classmethod
    def of(cls, rows: list[RunRow]) -> SeasonAggregate:
        keys = list(rows[0].kpis)
        vals = {k: np.array([r.kpis[k] for r in rows]) for k in keys}
        diag = {k: float(np.mean([r.diagnostics[k] for r in rows])) for k in rows[0].diagnostics}
        mpc = None
        if rows[0].mpc is not None:
            mpc = {k: float(np.mean([r.mpc[k] for r in rows if r.mpc is not None])) for k in rows[0].mpc}
        return cls(
            mean={k: float(v.mean()) for k, v in vals.items()},
            std={k: float(v.std(ddof=1)) if v.size > 1 else 0.0 for k, v in vals.items()},
            n=len(rows),
            diagnostics=diag,
            mpc=mpc,
        )

    def to_json(self) -> dict[str, object]:
        d: dict[str, object] = {"mean": self.mean, "std": self.std, "n": self.n, "diagnostics": self.diagnostics}
        if self.mpc is not None:
            d["mpc"] = self.mpc
        return d


# mode -> controller -> season -> aggregate
Aggregates = dict[str, dict[str, dict[str, SeasonAggregate]]]


@dataclass(frozen=True)
class StudyResult:
    """The phase-3 study: the runs, their aggregates per as-built mode, the price of
    mismatch (drawn minus exact) and the MPC-to-``curve_aq`` comparisons."""

    meta: dict[str, object]
    reference: dict[str, object]
    goals: dict[str, str]
    runs: list[RunRow]
    aggregates: Aggregates
    price_of_mismatch: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    comparisons: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)
    bandwidth: dict[str, object] | None = None

    @property
    def primary_mode(self) -> str:
        return str(self.meta["primary_mode"])

    def aggregate(self, controller: str, season: str, mode: str | None = None) -> SeasonAggregate:
        return self.aggregates[mode or self.primary_mode][controller][season]

    def with_bandwidth(self, bandwidth: dict[str, object]) -> StudyResult:
        return StudyResult(
            self.meta,
            self.reference,
            self.goals,
            self.runs,
            self.aggregates,
            self.price_of_mismatch,
            self.comparisons,
            bandwidth,
        )

    def to_json(self) -> dict[str, object]:
        """study.json: the primary mode's aggregates at the top level (``[controller][season]``),
        every further mode under its name."""
        out: dict[str, object] = {
            "meta": self.meta,
            "reference": self.reference,
            "goals": self.goals,
            "runs": [r.to_json() for r in self.runs],
        }
        for mode, per in self.aggregates.items():
            block = {ctl: {s: a.to_json() for s, a in seasons.items()} for ctl, seasons in per.items()}
            if mode == self.primary_mode:
                out.update(block)
            else:
                out[mode] = block
        if self.price_of_mismatch:
            out["price_of_mismatch"] = self.price_of_mismatch
        if self.comparisons:
            out["comparisons"] = self.comparisons
        if self.bandwidth is not None:
            out["bandwidth"] = self.bandwidth
        return out
