"""The phase-3 report: text tables that fit an 80-column terminal or log, report.md, the
KPI plot.

Means are printed to the precision the seeds support: the last printed digit is the
order of magnitude of the standard error of the mean (SD / sqrt(n)), so a figure never
shows more digits than another set of seeds would reproduce.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from flocktwin.study.phase3 import CONTROLLERS, GOALS, MISMATCH_KEYS, REFERENCE

WIDTH = 80
# (KPI key, label): welfare at bird level and in the worst zone, humidity rules, energy by
# carrier, cost, emissions, production
TABLE_ROWS = (
    ("time_in_tnz_pct", "TNZ, bird level %"),
    ("time_in_tnz_all_zones_pct", "TNZ, every zone %"),
    ("time_in_rh_adjusted_tnz_pct", "TNZ, RH-adjusted %"),
    ("nh3_hours_over_20ppm", "NH3 > 20 ppm, birds h"),
    ("nh3_hours_over_20ppm_any_zone", "NH3 > 20 ppm, any zone h"),
    ("nh3_dose_ppm_h", "NH3 dose > 20 ppm, ppm h"),
    ("co2_hours_over_3000ppm", "CO2 > 3000 ppm, birds h"),
    ("co2_hours_over_3000ppm_any_zone", "CO2 > 3000, any zone h"),
    ("rh_hours_over_90pct", "RH > 90 %, birds h"),
    ("rh_hours_over_90pct_any_zone", "RH > 90 %, any zone h"),
    ("rh_hours_below_45pct_week1", "RH < 45 % in week 1 h"),
    ("eu_rh48_hours_over_70pct", "EU 48-h RH > 70 % h"),
    ("propane_litres", "propane L"),
    ("propane_kwh_lhv", "propane heat kWh (LHV)"),
    ("electricity_kwh", "electricity kWh"),
    ("energy_cost_usd", "energy cost $"),
    ("co2e_kg", "CO2e kg"),
    ("energy_total_kwh", "heat + electricity kWh"),
    ("actuation_travel_pct", "actuator travel %"),
    ("final_body_weight_g", "body weight g"),
    ("fcr", "FCR"),
    ("mortality_pct", "mortality %"),
    ("stocking_density_kg_m2", "stocking density kg/m2"),
)


def mean_sd(m: float, sd: float, n: int) -> str:
    """'mean ± SD' rounded at the standard error's order of magnitude (two decimals at most)."""
    se = sd / math.sqrt(n) if n > 1 else 0.0
    if se > 0 and math.isfinite(se):
        dec = min(max(-math.floor(math.log10(se)), 0), 2)
    else:
        dec = 2 if abs(m) < 10 else (1 if abs(m) < 1000 else 0)
    return f"{m:,.{dec}f} ± {sd:,.{dec}f}" if n > 1 else f"{m:,.{dec}f}"


def text_table(title: str, header: list[str], rows: list[list[str]], width: int = WIDTH) -> list[str]:
    """A plain table of ``rows`` under ``header`` (first column the label), split into column
    groups so that no line is wider than ``width``."""
    w0 = max(len(header[0]), *(len(r[0]) for r in rows)) if rows else len(header[0])
    cols = list(range(1, len(header)))
    wcol = {c: max(len(header[c]), *(len(r[c]) for r in rows)) if rows else len(header[c]) for c in cols}
    groups: list[list[int]] = []
    cur: list[int] = []
    used = w0
    for c in cols:
        if cur and used + 2 + wcol[c] > width:
            groups.append(cur)
            cur, used = [], w0
        cur.append(c)
        used += 2 + wcol[c]
    if cur:
        groups.append(cur)
    out = [title]
    for g in groups:
        out.append(header[0].ljust(w0) + "".join("  " + header[c].rjust(wcol[c]) for c in g))
        for r in rows:
            out.append(r[0].ljust(w0) + "".join("  " + r[c].rjust(wcol[c]) for c in g))
        out.append("")
    return out


def season_rows(per_ctl: dict[str, object], season: str) -> tuple[list[str], list[list[str]]]:
    """Header and rows of one season's table over the controllers present."""
    ctls = [c for c in CONTROLLERS if season in per_ctl.get(c, {})] + sorted(
        c
        for c in per_ctl
        if c not in CONTROLLERS and season in per_ctl[c]  # type: ignore[operator]
    )
    rows = []
    for key, label in TABLE_ROWS:
        cells = [label]
        for c in ctls:
            e = per_ctl[c][season]  # type: ignore[index]
            cells.append(mean_sd(e["mean"][key], e["std"][key], int(e["n"])) if key in e["mean"] else "")
        rows.append(cells)
    return ["KPI", *ctls], rows


def _mode_block(study: dict[str, object], mode: str) -> dict[str, object]:
    if mode == study["meta"].get("primary_mode", "drawn"):  # type: ignore[union-attr]
        return {c: study[c] for c in study if c in CONTROLLERS or _is_controller(study[c])}
    return study.get(mode, {})  # type: ignore[return-value]


def _is_controller(v: object) -> bool:
    return isinstance(v, dict) and bool(v) and all(isinstance(x, dict) and "mean" in x for x in v.values())


def text_lines(study: dict[str, object], width: int = WIDTH) -> list[str]:
    """The study's tables as lines of at most ``width`` characters: one table per as-built
    mode and season, then the price of mismatch and the reference design's figures."""
    meta = study["meta"]  # type: ignore[index]
    lines: list[str] = []
    seeds = meta["seeds"]  # type: ignore[index]
    for mode in meta.get("modes", ["drawn"]):  # type: ignore[union-attr]
        per = _mode_block(study, mode)
        what = "as-built house drawn from the blueprint" if mode == "drawn" else "house built exactly to the blueprint"
        for season, start in meta["seasons"].items():  # type: ignore[union-attr]
            header, rows = season_rows(per, season)
            title = f"{season} (placed {start}), {what}; mean ± SD over seeds {seeds}"
            lines += text_table(title, header, rows, width)
    price = study.get("price_of_mismatch")
    if isinstance(price, dict) and price:
        ctls = [c for c in CONTROLLERS if c in price] + sorted(c for c in price if c not in CONTROLLERS)
        for season in meta["seasons"]:  # type: ignore[union-attr]
            rows = []
            for k in MISMATCH_KEYS:
                rows.append([k, *(f"{price[c].get(season, {}).get(k, float('nan')):+,.1f}" for c in ctls)])
            lines += text_table(f"price of mismatch, {season}: drawn minus exact (means)", ["KPI", *ctls], rows, width)
    lines.append("reference design Table II (RBC -> hybrid MPC): TNZ 82 -> 96 %, NH3 > 20 ppm 48 -> 5 h,")
    lines.append("energy 4,200 -> 3,570 kWh per cycle (carrier not stated)")
    return [ln[:width] if len(ln) > width else ln for ln in wrap_lines(lines, width)]


def wrap_lines(lines: list[str], width: int) -> list[str]:
    out = []
    for ln in lines:
        while len(ln) > width:
            cut = ln.rfind(" ", 0, width)
            cut = width if cut <= 0 else cut
            out.append(ln[:cut])
            ln = "  " + ln[cut:].lstrip()
        out.append(ln)
    return out


def write_report(study: dict[str, object], out: Path) -> dict[str, Path]:
    """study.json, report.md and a KPI comparison plot."""
    out.mkdir(parents=True, exist_ok=True)
    pj = out / "study.json"
    pj.write_text(json.dumps(study, indent=2, default=str, allow_nan=True))
    pp = out / "kpis.png"
    _plot_kpis(study, pp)
    pm = out / "report.md"
    pm.write_text(report_markdown(study))
    return {"study": pj, "plot": pp, "report": pm}


def report_markdown(study: dict[str, object]) -> str:
    m = study["meta"]  # type: ignore[index]
    lines = [
        "# flocktwin study, phase 3: 42-day closed loop",
        "",
        f"Preset `{m['preset']}`, weather `{m['weather']}`, {m['days']:g} days per cycle, seeds {m['seeds']},"  # type: ignore[index]
        f" placements {m['seasons']}, as-built modes {m.get('modes', ['drawn'])}; wall time {m['wall_s']:.0f} s."  # type: ignore[index,union-attr]
        " Values are mean ± standard deviation over seeds, measured on the testbed's true state, printed to"
        " the standard error's precision.",
        "",
    ]
    for mode in m.get("modes", ["drawn"]):  # type: ignore[union-attr]
        per = _mode_block(study, mode)
        for season in m["seasons"]:  # type: ignore[index]
            header, rows = season_rows(per, season)
            lines += [f"## {season}, as-built mode `{mode}`", "", "| " + " | ".join(header) + " |"]
            lines.append("|---" * len(header) + "|")
            lines += ["| " + " | ".join(r) + " |" for r in rows]
            lines.append("")
    price = study.get("price_of_mismatch")
    if isinstance(price, dict) and price:
        lines += ["## Price of mismatch (drawn minus exact, means over seeds)", ""]
        for ctl, per in price.items():
            for season, d in per.items():
                lines.append(f"- {ctl} {season}: " + ", ".join(f"{k} {v:+,.1f}" for k, v in d.items()))
        lines.append("")
    lines += [
        "Reference design Table II (RBC -> hybrid MPC): TNZ 82 -> 96 %, NH3 > 20 ppm 48 -> 5 h, energy"
        f" 4,200 -> 3,570 kWh ({REFERENCE['energy_total_kwh']}).",
        "",
        f"Energy: {m['energy_note']}.",  # type: ignore[index]
        "",
    ]
    bw = study.get("bandwidth")
    if isinstance(bw, dict):
        lines += [
            "## Bandwidth (phase 2 row)",
            "",
            "| scenario | MB/day | records sent | lost | duplicates |",
            "|---|---|---|---|---|",
        ]
        for name, sc in bw["scenarios"].items():
            lines.append(
                f"| {name} | {sc['mb_per_day']:,.2f} | {sc['records_sent']:,} | {sc['records_lost']:,} |"
                f" {sc['duplicates']:,} |"
            )
        lines += ["", "Reference design: 5,400 -> 180 MB/day. Our goal: <= 18 MB/day, every record delivered.", ""]
    lines += ["## MPC solver and welfare slack (mean over seeds)", ""]
    for s, e in study.get("mpc", {}).items():  # type: ignore[union-attr]
        if "mpc" in e:
            lines.append(f"- {s}: " + ", ".join(f"{k} {v:.3g}" for k, v in e["mpc"].items()))
    lines += ["", "## Goals (beyond the reference design)", ""]
    for k, g in GOALS.items():
        lines.append(f"- {k}: {g}")
    lines += ["", "Plots: `kpis.png` and one overview per controller, season and mode (first seed).", ""]
    return "\n".join(lines)


def _plot_kpis(study: dict[str, object], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seasons = list(study["meta"]["seasons"].keys())  # type: ignore[index]
    keys = (
        "time_in_tnz_pct",
        "nh3_hours_over_20ppm",
        "co2_hours_over_3000ppm",
        "energy_cost_usd",
        "actuation_travel_pct",
        "final_body_weight_g",
    )
    ctls = [c for c in CONTROLLERS if c in study]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.2 * len(keys), 3.6))
    width = 0.8 / max(len(ctls), 1)
    for ax, key in zip(axes, keys, strict=True):
        for i, ctl in enumerate(ctls):
            ms, sds = [], []
            for s in seasons:
                e = study.get(ctl, {}).get(s)  # type: ignore[union-attr]
                ms.append(e["mean"][key] if e else np.nan)
                sds.append(e["std"][key] if e else 0.0)
            ax.bar(np.arange(len(seasons)) + i * width, ms, width, yerr=sds, label=ctl)
        ax.set_xticks(np.arange(len(seasons)) + width)
        ax.set_xticklabels(seasons)
        ax.set_title(key, fontsize=8)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=max(len(ctls), 1), fontsize=8)
    fig.tight_layout(rect=(0, 0, 1, 0.9))
    fig.savefig(path, dpi=110)
    plt.close(fig)
