"""Evaluation of the cloud's analytics on seeded injected events in the testbed.

The cloud never sees the testbed: this module runs testbed houses, turns their 1-Hz
measurements into what the edge sends (hourly statistics per signal; with ``ekf=True`` the
hourly twin snapshot of a 1-Hz EKF on the blueprint's nominal parameters, stream ``twin``)
and hands those to the cloud's pure functions (``cloud/anomaly.py``,
``cloud/maintenance.py``). Injections change the hidden house at a drawn hour:

- ``nh3_leak``: a drinker-line leak, ``magnitude`` litres an hour onto the litter of two
  adjacent zones from the onset on (wet litter: faster uric-acid hydrolysis and NH3 release);
- ``activity_drop``: the flock's heat (and so moisture and CO2) production times
  ``factor`` from the onset on (a lethargic, sick flock);
- ``fan_derate``: every side-wall and tunnel fan's free-air flow times ``factor`` (worn
  belts, dirty shutters).

Mortality works on the daily sheet, which the edge does not send: daily dead and culled
birds are drawn (negative binomial, dispersion ``MORT_DISPERSION``) around the testbed's
own baseline hazard (``flock.baseline_mortality_*``), with spikes of a drawn size added.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from flocktwin.config import load_preset
from flocktwin.control import load_controller
from flocktwin.control.base import controller_context
from flocktwin.edge.compression import hourly_stats
from flocktwin.testbed.house import make_house
from flocktwin.testbed.weather_service import weather_service_for
from flocktwin.twin import layout as T
from flocktwin.twin.observe import Observer, start_ekf
from flocktwin.twin.params import nominal_params

log = logging.getLogger(__name__)

NOT_SENT = ("lights", "age_days")  # as the edge gateway: not telemetry
MORT_DISPERSION = 8.0  # negative-binomial size: day-to-day variance ~ mean + mean^2 / 8 [-]


@dataclass
class Injection:
    kind: str  # nh3_leak, activity_drop, fan_derate
    start_h: float  # hours after the run's start
    magnitude: float  # litres (nh3_leak) or factor (activity_drop, fan_derate)


@dataclass
class HouseRun:
    """What the edge would have sent: hourly statistics records (the cloud's format) and,
    with the EKF, the hourly twin snapshots (``{"t", "state"}``)."""

    stats: list[dict[str, Any]]
    twin: list[dict[str, Any]] = field(default_factory=list)
    birds_placed: int = 0
    as_built: dict[str, float] = field(default_factory=dict)


def _inject(house: Any, inj: Injection) -> None:
    """Change the hidden house (testbed internals: scoring code only)."""
    P = house._P
    if inj.kind == "fan_derate":
        house._P = P._replace(sw_q0=P.sw_q0 * inj.magnitude, tu_q0=P.tu_q0 * inj.magnitude)
    elif inj.kind == "activity_drop":
        house._P = P._replace(heat_scale=P.heat_scale * inj.magnitude)
    elif inj.kind == "nh3_leak":  # called every minute from the onset on
        from flocktwin.testbed import layout as L

        nz = house._Z.shape[1]
        z = min(nz - 2, max(0, nz // 2 - 1))
        house._Z[L.LW, z : z + 2] += 0.5 * inj.magnitude / 60.0  # kg of water per zone and minute
    else:
        raise ValueError(f"unknown injection kind {inj.kind!r} (nh3_leak, activity_drop, fan_derate)")


def run_house(
    seed: int,
    hours: int,
    injection: Injection | None = None,
    ekf: bool = False,
    start_day: float = 0.0,
    preset: str = "default",
    controller: str = "rbc",
) -> HouseRun:
    """A testbed house (``preset``, seed) under ``controller`` for ``hours`` from placement
    (``start_day`` of age: the house runs from placement, the records start there), with at
    most one injection; returns what its edge would have sent."""
    days = start_day + hours / 24.0 + 0.05
    cfg = load_preset(preset, {"scenario": {"days": days}})
    house = make_house(cfg, seed)
    ctl = load_controller(controller)
    ctl.reset(controller_context(house.spec, house.design))
    names = [s.name for s in house.spec.measurements]
    sent = [j for j, n in enumerate(names) if n not in NOT_SENT]
    obs = filt = None
    if ekf:
        ws = weather_service_for(house, seed)
        obs = Observer.for_design(house.design, names, ws.pressure_pa)
        p = nominal_params(house.design, ws.annual_mean_c, ws.pressure_pa)
    y = house.advance({}, 1.0)
    t_begin = 86400.0 * start_day
    stats: list[dict[str, Any]] = []
    twin: list[dict[str, Any]] = []
    rows: list[np.ndarray] = []
    done = False
    while house.t < t_begin + 3600.0 * hours - 1e-6:
        if injection is not None and house.t >= t_begin + 3600.0 * injection.start_h:
            if not done or injection.kind == "nh3_leak":
                _inject(house, injection)
            done = True
        u = ctl.step(house.t, y.latest())
        y = house.advance(u, 60.0)
        if obs is not None:
            Uk, Wk, Yk = obs.arrays(names, y.values, ws.irradiance(y.t))
            if filt is None:
                filt = start_ekf(obs, Yk, Wk, p, cfg.flock.birds_placed)
            filt.run(Uk, Wk, Yk)
        if house.t <= t_begin:
            continue
        rows.append(np.asarray(y.values)[:, sent])
        if len(rows) == 60:
            v = np.vstack(rows)
            rows = []
            t_end = 3600.0 * (len(stats) + 1)  # the hour's end from the records' start [s]
            sig = {names[j]: hourly_stats(v[:, i]) for i, j in enumerate(sent)}
            stats.append({"t": t_end, "t_start": t_end - 3600.0, "signals": sig})
            if filt is not None:
                twin.append({"t": t_end, "state": dict(zip(T.STATE_NAMES, map(float, filt.state), strict=True))})
    return HouseRun(stats, twin, int(cfg.flock.birds_placed), dict(house.oracle().as_built()))


def daily_mortality(
    rng: np.random.Generator, days: int, birds: int, spikes: dict[int, float], preset: str = "default"
) -> list[dict[str, Any]]:
    """A flock's daily sheet: dead + culled birds per day of age around the testbed's
    baseline hazard (negative binomial), with ``spikes`` {day: extra fraction of the birds
    alive} added. Rows as the cloud stores them (``day``, ``mortality``, ``culls``)."""
    fk = load_preset(preset).flock
    alive = birds
    out = []
    for d in range(days):
        pct = fk.baseline_mortality_first_week_pct_d if d < 7 else fk.baseline_mortality_pct_d
        mu = alive * pct / 100.0
        n = int(rng.negative_binomial(MORT_DISPERSION, MORT_DISPERSION / (MORT_DISPERSION + mu)))
        n += round(alive * spikes.get(d, 0.0))
        alive -= n
        out.append({"day": d, "mortality": n, "culls": 0})
    return out


# ----------------------------------------------------------------------------- evaluations
CLIMATE_KINDS = {"nh3_leak": "NH3_RISE", "activity_drop": "ACTIVITY_DROP"}
MATCH_H = 24.0  # an alarm within this long after the onset is a detection [h]


def _design(preset: str = "default") -> Any:
    return load_preset(preset).design_view()


def _score(episodes: dict[str, list[Any]], t_onset_s: float | None, code: str | None) -> dict[str, Any]:
    """Detections and false alarms of one run: an alarm of the injected code raised within
    MATCH_H after the onset is the detection; every other alarm is false."""
    hit, false = None, {c: 0 for c in episodes}
    for c, eps in episodes.items():
        for ep in eps:
            ok = c == code and t_onset_s is not None and t_onset_s <= ep.t_raise <= t_onset_s + 3600.0 * MATCH_H
            if ok and hit is None:
                hit = ep
            elif not ok:
                false[c] += 1
    return {"hit": hit, "false": sum(false.values()), "false_by_code": false}


def evaluate_anomaly(
    runs: int = 6, clean: int = 3, seed: int = 1, days: float = 4.0, start_day: float = 10.0
) -> dict[str, Any]:
    """The climate detectors (NH3 rise, activity drop) on ``runs`` testbed houses with one
    drawn injection each (alternating kinds; onset 48-72 h in, after the detectors' 54-h
    reference; NH3 leaks 200-600 L/h, activity factors 0.6-0.8) and ``clean`` houses without,
    plus the mortality detector on 200 drawn 42-day sheets (100 with one spike of 0.1-0.5 %
    of the birds on a drawn day 10-40). Seeds: house ``seed + r``; draws from ``seed``."""
    from flocktwin.cloud.anomaly import AnomalyDetector, mortality_anomalies

    rng = np.random.default_rng(seed)
    det = AnomalyDetector(_design())
    per, farm_days = [], 0.0
    by_kind: dict[str, dict[str, list[float]]] = {}
    false_total = 0
    false_by: dict[str, int] = {}
    for r in range(runs + clean):
        kind = None if r >= runs else ("nh3_leak", "activity_drop")[r % 2]
        inj = None
        if kind is not None:
            mag = float(rng.uniform(200, 600)) if kind == "nh3_leak" else float(rng.uniform(0.6, 0.8))
            inj = Injection(kind, float(rng.uniform(48.0, 72.0)), mag)
        run = run_house(seed + r, int(24 * days), inj, start_day=start_day)
        eps = det.climate(run.stats)
        onset = None if inj is None else 3600.0 * inj.start_h
        sc = _score(eps, onset, CLIMATE_KINDS.get(kind or ""))
        farm_days += days
        false_total += sc["false"]
        for c, n in sc["false_by_code"].items():
            false_by[c] = false_by.get(c, 0) + n
        row: dict[str, Any] = {"seed": seed + r, "kind": kind or "clean", "false_alarms": sc["false_by_code"]}
        if inj is not None:
            row.update(start_h=inj.start_h, magnitude=inj.magnitude, detected=sc["hit"] is not None)
            k = by_kind.setdefault(kind or "", {"n": [], "delay_h": []})
            k["n"].append(1.0)
            if sc["hit"] is not None:
                row["delay_h"] = (sc["hit"].t_raise - onset) / 3600.0
                k["delay_h"].append(row["delay_h"])
        per.append(row)
    # mortality on drawn sheets, beside the MORTALITY_SPIKE rule's own test on the same sheets
    m_hits, m_false, m_delay, m_n = 0, 0, [], 100
    r_hits, r_false = 0, 0
    for i in range(2 * m_n):
        spike = {int(rng.integers(10, 41)): float(rng.uniform(0.001, 0.005))} if i < m_n else {}
        sheet = daily_mortality(rng, 42, 25000, spike)
        found = mortality_anomalies(sheet, 25000)
        day = next(iter(spike), None)
        hit = [f for f in found if day is not None and day <= f.day <= day + 2]
        m_hits += bool(hit)
        m_false += len(found) - (1 if hit else 0)
        if hit:
            m_delay.append(float(hit[0].day - day))
        rule = _rule_spike_days(sheet, 25000)
        r_hit = day is not None and any(day <= d <= day + 2 for d in rule)
        r_hits += r_hit
        r_false += len(rule) - (1 if r_hit else 0)

    def _sum(k: str) -> dict[str, Any]:
        d = by_kind.get(k, {"n": [], "delay_h": []})
        n, found = len(d["n"]), len(d["delay_h"])
        return {"events": n, "detected": found, "recall": found / n if n else float("nan"),
                "delay_h_median": float(np.median(d["delay_h"])) if found else float("nan"),
                "delay_h_max": float(max(d["delay_h"])) if found else float("nan")}  # fmt: skip

    detected = sum(1 for r in per if r.get("detected"))
    return {
        "seed": seed,
        "days": days,
        "start_day": start_day,
        "nh3_rise": _sum("nh3_leak"),
        "activity_drop": _sum("activity_drop"),
        "climate_false_alarms": false_total,
        "false_alarms_by_code": false_by,
        "climate_farm_days": farm_days,
        "false_alarms_per_farm_day": false_total / farm_days if farm_days else float("nan"),
        "climate_precision": detected / (detected + false_total) if detected + false_total else float("nan"),
        "mortality": {
            "sheets_with_spike": m_n,
            "sheets_clean": m_n,
            "recall": m_hits / m_n,
            "false_alarms": m_false,
            "false_alarms_per_flock_day": m_false / (2 * m_n * 42),
            "precision": m_hits / (m_hits + m_false) if m_hits + m_false else float("nan"),
            "delay_d_median": float(np.median(m_delay)) if m_delay else float("nan"),
            "rule_recall": r_hits / m_n,
            "rule_false_alarms": r_false,
            "rule_precision": r_hits / (r_hits + r_false) if r_hits + r_false else float("nan"),
        },
        "per_run": per,
    }


def _rule_spike_days(sheet: list[dict[str, Any]], birds: int) -> list[int]:
    """The days the MORTALITY_SPIKE rule (``rules.mortality_spike``) flags on a sheet."""
    from flocktwin.cloud.rules import SPIKE_FACTOR, SPIKE_FRACTION

    by = {int(d["day"]): int(d["mortality"]) + int(d["culls"]) for d in sheet}
    out, alive = [], birds
    for day in sorted(by):
        before = [by.get(k, 0) for k in range(max(day - 7, 0), day)]
        base = float(np.median(before)) if before else 0.0
        if by[day] > SPIKE_FRACTION * alive and by[day] > SPIKE_FACTOR * base:
            out.append(day)
        alive -= by[day]
    return out


def evaluate_fan(
    runs: int = 4, clean: int = 2, seed: int = 1, days: float = 3.0, start_day: float = 10.0, ekf: bool = False
) -> dict:
    """Fan-performance loss (``maintenance.fan_derate``) on ``runs`` testbed houses with every
    fan's free-air flow derated by a drawn 10-30 % from a drawn 30-48 h on, and ``clean``
    houses without: detection delay and the derate estimate's error. With ``ekf``, each house
    also runs the edge's 1-Hz EKF on the blueprint's parameters (as the MPC's estimator) and
    its hourly ``theta_vent`` is summarised: range, and the median after the onset (a clean
    house: after 36 h) less the median of the 24 h before."""
    from flocktwin.cloud.maintenance import fan_derate

    rng = np.random.default_rng(seed)
    design = _design()
    per, delays, errs, false = [], [], [], 0
    for r in range(runs + clean):
        inj = None
        if r < runs:
            inj = Injection("fan_derate", float(rng.uniform(30.0, 48.0)), 1.0 - float(rng.uniform(0.1, 0.3)))
        run = run_house(seed + r, int(24 * days), inj, ekf=ekf, start_day=start_day)
        f = fan_derate(run.stats, design, run.twin)
        row: dict[str, Any] = {"seed": seed + r, "derate": None if inj is None else 1.0 - inj.magnitude,
                               "start_h": None if inj is None else inj.start_h,
                               "found_h": None if f is None else f.t_detect / 3600.0,
                               "estimate": None if f is None else f.derate}  # fmt: skip
        if run.twin:
            tv = np.array([x["state"]["theta_vent"] for x in run.twin])
            th = np.array([x["t"] for x in run.twin]) / 3600.0
            on = 36.0 if inj is None else inj.start_h
            before, after = tv[(th > on - 24) & (th <= on)], tv[th > on]
            change = float(np.median(after) - np.median(before))
            row["twin_theta_vent"] = {"min": float(tv.min()), "max": float(tv.max()), "change": change}
        if inj is None or f is None or f.t_detect < 3600.0 * inj.start_h:
            false += f is not None
        else:
            delays.append(f.t_detect / 3600.0 - inj.start_h)
            errs.append(f.derate - (1.0 - inj.magnitude))
            row["delay_h"] = delays[-1]
        per.append(row)
    return {
        "seed": seed,
        "days": days,
        "runs": runs,
        "clean": clean,
        "detected": len(delays),
        "false_alarms": false,
        "delay_h_median": float(np.median(delays)) if delays else float("nan"),
        "delay_h_max": float(max(delays)) if delays else float("nan"),
        "derate_error_pts_median": 100.0 * float(np.median(np.abs(errs))) if errs else float("nan"),
        "derate_error_pts_max": 100.0 * float(max(np.abs(errs))) if errs else float("nan"),
        "derate_bias_pts_mean": 100.0 * float(np.mean(errs)) if errs else float("nan"),
        "per_run": per,
    }


def simulated_flock_report(seed: int = 1, days: int = 42, out_dir: str = ".") -> dict[str, Any]:
    """A testbed flock of ``days`` from placement (default preset, the RBC) through the
    welfare report (``cloud/report.py``) from what its edge would have sent: the hourly
    statistics, and a daily sheet drawn around the testbed's mortality (``daily_mortality``,
    seeded) with no weighing (the density from the Ross objective). Writes
    ``welfare-<seed>.html`` and ``.pdf`` to ``out_dir``; returns the paths and the totals."""
    from pathlib import Path

    from flocktwin.cloud import report, views
    from flocktwin.cloud.templating import render_string

    run = run_house(seed, 24 * days)
    sheet = daily_mortality(np.random.default_rng(seed), days, run.birds_placed, {})
    flock = {"id": 1, "name": f"testbed flock, seed {seed}", "strain": "Ross 308", "birds_placed": run.birds_placed,
             "placed_at": 0.0, "ended_at": 86400.0 * days}  # fmt: skip
    rep = views.clean(report.build("testbed", flock, sheet, run.stats, [], _design()))
    data = report.pdf(rep)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    html, pdf = out / f"welfare-{seed}.html", out / f"welfare-{seed}.pdf"
    html.write_text(render_string("report.html", r=rep, sha=report.sha256(data)), encoding="utf-8")
    pdf.write_bytes(data)
    return {"html": str(html), "pdf": str(pdf), "sha256": report.sha256(data), "hours": rep["hours"],
            "days": len(rep["days"]), "hours_over": rep["hours_over"], "peak_density_kg_m2": rep["peak_density_kg_m2"],
            "density_note": rep["density_note"], "cum_mortality_pct": rep["days"][-1]["cum_mortality_pct"]}  # fmt: skip
