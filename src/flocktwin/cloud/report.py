"""The per-flock welfare compliance report (Council Directive 2007/43/EC), from the stored
data alone: the hourly statistics the edge sent, the flock's daily sheet and the alerts.

Per day of age: mortality and culls (daily and cumulative), the house's temperature,
relative humidity, NH3 and CO2 (means over the house's sensors of the hourly means; the
day's minimum and maximum of the hourly extremes) and the hours whose mean exceeded the
Annex II limits (NH3 20 ppm, CO2 3,000 ppm at the birds' head level), the hours with RH
above the blueprint's limit; the stocking density in kg/m² (live birds times the day's
sample weight, or the Ross 308 objective for the age where no weight was recorded: said
so per day) against 33, 39 and 42 kg/m² (Article 3); and the alerts of the flock's period
with their handling (who acknowledged, when, the note).

Annex II also asks that, above 30 °C outdoors in the shade, the house stays within 3 K of
outdoors, and that the mean RH over 48 h stay under 70 % when it is below 10 °C outdoors:
both are evaluated from the hourly outdoor and indoor means and reported as hours.

The HTML is a template of the package; the PDF is drawn by matplotlib (its PDF backend,
with a fixed creation date, so the same data give the same bytes: ``sha256`` says so).
"""

from __future__ import annotations

import hashlib
import io
import math
from typing import Any

import numpy as np

from flocktwin import standards
from flocktwin.config.design import HouseDesign

ALERT_FIELDS = ("id", "code", "severity", "title", "raised_at", "cleared_at", "status", "acked_by_name", "acked_at",
                "ack_note")  # fmt: skip
DENSITY_LIMITS = (33.0, 39.0, 42.0)  # kg/m², Article 3 (2), (3)-(4), (5)


def _grp(signals: dict[str, Any], prefix: str, key: str = "mean") -> float | None:
    vs = [
        float(s[key])
        for k, s in signals.items()
        if k.startswith(prefix) and k != "rh_out" and s.get(key) is not None and math.isfinite(float(s[key]))
    ]
    if not vs:
        return None
    return {"mean": float(np.mean(vs)), "min": min(vs), "max": max(vs)}.get(key, float(np.mean(vs)))


def _sig(signals: dict[str, Any], name: str) -> float | None:
    s = signals.get(name)
    if s is None or s.get("mean") is None or not math.isfinite(float(s["mean"])):
        return None
    return float(s["mean"])


def build(
    farm: str,
    flock: dict[str, Any],
    days: list[dict[str, Any]],
    stats: list[dict[str, Any]],
    alerts: list[dict[str, Any]],
    design: HouseDesign,
) -> dict[str, Any]:
    """The report's content (plain values): per day, totals, density and alerts."""
    w = design.welfare
    placed_at = float(flock["placed_at"])
    sheet = {int(d["day"]): d for d in days}
    by_day: dict[int, list[dict[str, Any]]] = {}
    for r in stats:
        by_day.setdefault(int((float(r["t_start"]) - placed_at) // 86400), []).append(r)
    area = design.floor_area_m2
    alive = int(flock["birds_placed"])
    rh48: list[tuple[float | None, float | None]] = []
    rows = []
    for day in sorted(set(by_day) | set(sheet)):
        if day < 0:
            continue
        hours = by_day.get(day, [])
        d = sheet.get(day, {})
        dead = int(d.get("mortality", 0) or 0) + int(d.get("culls", 0) or 0)
        alive -= dead
        row: dict[str, Any] = {"day": day, "mortality": int(d.get("mortality", 0) or 0),
                               "culls": int(d.get("culls", 0) or 0), "hours": len(hours)}  # fmt: skip
        row["cum_mortality_pct"] = 100.0 * (int(flock["birds_placed"]) - alive) / int(flock["birds_placed"])
        for q, prefix in (("t", "temp_"), ("rh", "rh_"), ("nh3", "nh3_"), ("co2", "co2_")):
            means = [m for m in (_grp(h["signals"], prefix) for h in hours) if m is not None]
            mins = [m for m in (_grp(h["signals"], prefix, "min") for h in hours) if m is not None]
            maxs = [m for m in (_grp(h["signals"], prefix, "max") for h in hours) if m is not None]
            row[f"{q}_mean"] = float(np.mean(means)) if means else None
            row[f"{q}_min"] = min(mins) if mins else None
            row[f"{q}_max"] = max(maxs) if maxs else None
        over = {"nh3": 0, "co2": 0, "rh": 0, "heat": 0, "rh48": 0}
        for h in hours:
            s = h["signals"]
            nh3, co2, rh, t = (_grp(s, p) for p in ("nh3_", "co2_", "rh_", "temp_"))
            t_out, rh_in = _sig(s, "t_out"), rh
            over["nh3"] += nh3 is not None and nh3 > w.nh3_max_ppm
            over["co2"] += co2 is not None and co2 > w.co2_max_ppm
            over["rh"] += rh is not None and rh > w.rh_max_pct
            over["heat"] += t is not None and t_out is not None and t_out > 30.0 and t - t_out > 3.0
            rh48.append((rh_in, t_out))
            window = [x for x in rh48[-48:] if x[0] is not None]
            if len(window) >= 48 and t_out is not None and t_out < 10.0:
                over["rh48"] += float(np.mean([x[0] for x in window])) > 70.0
        row["hours_over"] = over
        weight = d.get("weight_kg")
        row["weight_kg"] = float(weight) if weight else standards.expected_weight(float(day))
        row["weight_source"] = "sample" if weight else "Ross 308 objective"
        row["birds_alive"] = alive
        row["density_kg_m2"] = alive * row["weight_kg"] / area
        rows.append(row)
    totals = {k: sum(r["hours_over"][k] for r in rows) for k in ("nh3", "co2", "rh", "heat", "rh48")}
    peak_density = max((r["density_kg_m2"] for r in rows), default=0.0)
    band = next((lim for lim in DENSITY_LIMITS if peak_density <= lim), None)
    return {
        "farm": farm,
        "flock": {k: flock[k] for k in ("id", "name", "strain", "birds_placed", "placed_at", "ended_at")},
        "floor_area_m2": area,
        "limits": {"nh3_ppm": w.nh3_max_ppm, "co2_ppm": w.co2_max_ppm, "rh_pct": w.rh_max_pct},
        "days": rows,
        "hours_over": totals,
        "hours": sum(r["hours"] for r in rows),
        "peak_density_kg_m2": peak_density,
        "density_limit_kg_m2": band,
        "density_note": (
            f"within {band:g} kg/m²" if band is not None else f"above {DENSITY_LIMITS[-1]:g} kg/m²: not allowed"
        ),
        "alerts": [{k: a.get(k) for k in ALERT_FIELDS} for a in alerts],
    }


def pdf(rep: dict[str, Any]) -> bytes:
    """The report as a PDF (matplotlib's PDF backend; the same report, the same bytes)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_pdf import PdfPages
    from matplotlib.figure import Figure

    buf = io.BytesIO()
    with PdfPages(buf, metadata={"CreationDate": None, "Title": f"Welfare report {rep['flock']['name']}"}) as pp:
        fig = Figure(figsize=(8.27, 11.69))
        fig.text(0.06, 0.96, f"Welfare compliance report (EU 2007/43/EC): {rep['flock']['name']}", fontsize=13)
        lines = [
            f"farm {rep['farm']}, {rep['flock']['strain']}, {rep['flock']['birds_placed']} birds placed,"
            f" floor {rep['floor_area_m2']:.0f} m², {rep['hours']} hours of data",
            f"hours over the limits: NH3 > {rep['limits']['nh3_ppm']:g} ppm {rep['hours_over']['nh3']},"
            f" CO2 > {rep['limits']['co2_ppm']:g} ppm {rep['hours_over']['co2']},"
            f" RH > {rep['limits']['rh_pct']:g} % {rep['hours_over']['rh']},"
            f" heat (> 3 K over outdoors above 30 °C) {rep['hours_over']['heat']},"
            f" RH 48-h mean > 70 % below 10 °C outdoors {rep['hours_over']['rh48']}",
            f"peak stocking density {rep['peak_density_kg_m2']:.1f} kg/m²: {rep['density_note']}",
            f"alerts: {len(rep['alerts'])}",
        ]
        for i, ln in enumerate(lines):
            fig.text(0.06, 0.92 - 0.025 * i, ln, fontsize=8)
        cols = ["day", "dead", "cum %", "T mean", "RH mean", "NH3 max", "CO2 max", "h NH3", "h CO2", "kg/m²"]
        cells = [
            [str(r["day"]), str(r["mortality"] + r["culls"]), f"{r['cum_mortality_pct']:.2f}"]
            + [("–" if r[k] is None else f"{r[k]:.1f}") for k in ("t_mean", "rh_mean", "nh3_max", "co2_max")]
            + [str(r["hours_over"]["nh3"]), str(r["hours_over"]["co2"]), f"{r['density_kg_m2']:.1f}"]
            for r in rep["days"]
        ] or [["–"] * len(cols)]
        ax = fig.add_axes((0.06, 0.1, 0.88, 0.68))
        ax.axis("off")
        tab = ax.table(cellText=cells[:45], colLabels=cols, loc="upper center")
        tab.auto_set_font_size(False)
        tab.set_fontsize(7)
        pp.savefig(fig)
    return buf.getvalue()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ----------------------------------------------------------------------------- the archive
def archive(conn: Any, farm: str, rep: dict[str, Any], created_by: int | None, now: float) -> int:
    """Store a built report (the ``reports`` table): its content (plain JSON values) in
    ``params_json``, its PDF as the content with the PDF's SHA-256. The HTML is rendered from
    the stored content on download, so both formats come from what was archived. Returns
    the report's id."""
    import json

    import sqlalchemy as sa

    from flocktwin.cloud import db

    data = pdf(rep)
    res = conn.execute(
        sa.insert(db.reports).values(
            farm_id=farm,
            flock_id=rep["flock"]["id"],
            kind="welfare",
            status="ready",
            created_by=created_by,
            created_at=now,
            params_json=json.dumps(rep, separators=(",", ":"), default=str),
            content_type="application/pdf",
            content=data,
            sha256=sha256(data),
        )
    )
    return int(res.inserted_primary_key[0])


LIST_FIELDS = ("id", "farm_id", "flock_id", "kind", "status", "created_at", "sha256")


def archived(conn: Any, farms: list[str] | None, limit: int = 200) -> list[dict[str, Any]]:
    """The archived reports of ``farms`` (None: all), newest first, without their content;
    each with the flock's name, its days and hours of data and who made it."""
    import json

    import sqlalchemy as sa

    from flocktwin.cloud import db

    r = db.reports.c
    q = sa.select(db.reports, db.users.c.username.label("created_by_name")).outerjoin(
        db.users, db.users.c.id == r.created_by
    )
    if farms is not None:
        q = q.where(r.farm_id.in_(sorted(farms)))
    out = []
    for row in conn.execute(q.order_by(r.created_at.desc(), r.id.desc()).limit(limit)):
        m = row._mapping
        rep = json.loads(m["params_json"] or "{}")
        d = {k: m[k] for k in LIST_FIELDS}
        d.update(created_by=m["created_by_name"], flock_name=rep.get("flock", {}).get("name"),
                 days=len(rep.get("days", [])), hours=rep.get("hours", 0),
                 hours_over=rep.get("hours_over", {}))  # fmt: skip
        out.append(d)
    return out


def load(conn: Any, report_id: int) -> tuple[dict[str, Any], dict[str, Any], bytes] | None:
    """(the row without content, the report's content, the PDF bytes) or None."""
    import json

    import sqlalchemy as sa

    from flocktwin.cloud import db

    row = conn.execute(sa.select(db.reports).where(db.reports.c.id == report_id)).first()
    if row is None:
        return None
    m = row._mapping
    return {k: m[k] for k in LIST_FIELDS}, json.loads(m["params_json"] or "{}"), bytes(m["content"] or b"")
