"""Weekly retraining of the hybrid twin's residual from what the cloud store holds.

The store has, per farm, what the edges sent: hourly statistics, one swinging-door
history per signal and hour, the hour's last-minute snapshot and the edge twin's hourly
estimate (stream ``twin``: the EKF state, augmented multipliers included). Never the
testbed's truth. :func:`farm_windows` turns that into the trainer's 1-h windows:

- the 1-min means of every signal, from its door points interpolated at 1 s (a door
  archives a point whenever the signal leaves its band, so the interpolation is within the
  door's error bound, 0.5 × the sensor accuracy; a gap over ``readings.GAP_S`` is missing);
- flock age from the twin snapshots (``age_days``), the lights from the blueprint's
  lighting programme (darkness from ``dark_start_h`` for the day's dark hours), outdoor air
  from the farm's own sensors;
- irradiance: the store holds none (the edge's nowcast is not sent), so the cloud uses the
  Haurwitz clear-sky GHI at the site (pvlib); on cloudy days it overstates the sun, which is
  one reason the edge re-checks every version on its own data before activating it;
- a window starts at each twin snapshot that has the next one an hour later: the edge's
  estimate is the start state, the next 60 minutes are predicted and compared with the
  measured group means, as in the training design (``twin/training.py``). The context
  (lagged errors) is left unknown (flag 0): the edge runs the residual that way.

:func:`retrain` trains one network per blueprint over every farm of that blueprint
(PyTorch, lazily imported: ``ImportError`` with one line without the ``hybrid`` extra),
registers it in each farm's :class:`~flocktwin.twin.registry.ModelRegistry`
(``<registry>/<farm>/``) with the data range and the validation scores, and returns the
``ParameterUpdate`` per farm (the registry's ``.npz`` bytes and SHA-256) for the caller to
send. :class:`RetrainSchedule` says when the next weekly run is due on an injected clock.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

from flocktwin.cloud import db, farms, readings
from flocktwin.config.design import HouseDesign
from flocktwin.edge.model_update import group_means
from flocktwin.edge.protocol import Kind, ParameterUpdate
from flocktwin.twin import layout as T
from flocktwin.twin.observe import Observer
from flocktwin.twin.params import nominal_params
from flocktwin.twin.registry import ModelRegistry, ModelVersion
from flocktwin.twin.residual import kernel as K

log = logging.getLogger(__name__)

TWIN_STREAM = "twin"
WEEK_S = 7 * 86400.0
HORIZON = 60  # minutes per window, as the training design


class RetrainError(ValueError):
    """Retraining cannot run as asked; the message is one line saying why."""


def _torch_available() -> None:
    try:
        import torch  # noqa: F401
    except ImportError as exc:
        raise RetrainError("retraining needs PyTorch (the 'hybrid' extra): pip install 'flocktwin[hybrid]'") from exc


def _iso(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- inputs from the store
def clear_sky_ghi(design: HouseDesign, age_days: np.ndarray) -> np.ndarray:
    """Haurwitz clear-sky GHI at the site for flock ages [d] (plant time 0 = local midnight of
    the placement date, local time = UTC + longitude/15 h). [W/m²]"""
    import pandas as pd
    import pvlib

    tz = dt.timezone(dt.timedelta(hours=farms.utc_offset_h(design)))
    t0 = pd.Timestamp(dt.datetime.combine(design.placement_date, dt.time(0), tzinfo=tz))
    times = t0 + pd.to_timedelta(np.asarray(age_days, dtype=float), unit="D")
    sp = pvlib.solarposition.get_solarposition(pd.DatetimeIndex(times), design.site.latitude, design.site.longitude)
    return np.nan_to_num(pvlib.clearsky.haurwitz(sp["apparent_zenith"]).to_numpy().ravel())


def lights_on(design: HouseDesign, age_days: np.ndarray) -> np.ndarray:
    """1 where the blueprint's lighting programme has the lights on at these ages, else 0."""
    age = np.asarray(age_days, dtype=float)
    dark_h = np.asarray(design.flock.dark_hours(71), dtype=float)[np.clip(age.astype(int), 0, 70)]
    hod = (age * 24.0) % 24.0
    return np.where(((hod - design.flock.dark_start_h) % 24.0) < dark_h, 0.0, 1.0)


def _minute_means(t: np.ndarray, v: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Means over the minutes [grid[i], grid[i] + 60) of the door series (t, v) interpolated
    at 1 s; NaN where the series has a gap longer than GAP_S or no points. [signal units]"""
    out = np.full(grid.size, np.nan)
    ok = np.isfinite(v)
    t, v = t[ok], v[ok]
    if t.size < 2:
        return out
    ts = (grid[:, None] + np.arange(0.5, 60.0, 1.0)[None, :]).ravel()
    vi = np.interp(ts, t, v)
    j = np.clip(np.searchsorted(t, ts, side="right"), 1, t.size - 1)
    good = (ts >= t[0]) & (ts <= t[-1]) & ((t[j] - t[j - 1]) <= readings.GAP_S)
    vi[~good] = np.nan
    vi = vi.reshape(grid.size, 60)
    full = np.all(np.isfinite(vi), axis=1)
    out[full] = vi[full].mean(axis=1)
    return out


@dataclass
class FarmWindows:
    """A farm's training windows (``training.Windows``) and where they came from."""

    farm: str
    windows: object  # flocktwin.twin.training.Windows
    t_from: float  # first window's start [s since the epoch]
    t_to: float  # last window's end [s since the epoch]
    snapshots: int
    skipped: dict[str, int] = field(default_factory=dict)


def farm_windows(conn: Connection, farm: str, design: HouseDesign, t0: float, t1: float) -> FarmWindows:
    """The 1-h training windows of ``farm`` between record times t0 and t1 [s], from its
    twin snapshots and signal histories in the store (see the module docstring)."""
    from flocktwin.twin.training import Windows

    snaps = [
        s
        for s in readings.bodies(conn, farm, stream=TWIN_STREAM, kind=Kind.SNAPSHOT, t0=t0, t1=t1)
        if all(n in s["state"] and s["state"][n] is not None for n in T.STATE_NAMES) and "age_days" in s["state"]
    ]
    skipped = {"no next snapshot": 0, "missing inputs": 0, "missing measurements": 0}
    empty = FarmWindows(farm, None, t0, t0, len(snaps), skipped)
    if len(snaps) < 2:
        return empty
    ts = np.array([float(s["t"]) for s in snaps])
    ages = np.array([float(s["state"]["age_days"]) for s in snaps])
    names = [n for n in readings.signal_names(conn, farm) if n not in ("lights", "age_days")]
    obs = Observer.for_design(design, [*names, "age_days", "lights"])
    need = [n for n in names if n.startswith("pos_") or n in ("t_out", "rh_out")]
    # the minute grid: 60 minutes after each snapshot (the edge's hour starts 1 s after it)
    starts = [i for i in range(len(snaps) - 1) if abs(ts[i + 1] - ts[i] - 3600.0) <= 5.0]
    skipped["no next snapshot"] = len(snaps) - 1 - len(starts)
    if not starts:
        return empty
    grid = (ts[starts][:, None] + 60.0 * np.arange(HORIZON + 1)[None, :]).ravel()
    lo, hi = float(grid.min()) - 60.0, float(grid.max()) + 120.0
    cols = {}
    for n in names:
        pt, pv, _ = readings.door_points(conn, farm, n, lo, hi)
        cols[n] = _minute_means(pt, pv, grid)
    age = np.interp(grid + 30.0, ts, ages, left=np.nan, right=np.nan)
    # beyond the last snapshot the flock ages with the clock
    beyond = grid + 30.0 > ts[-1]
    age[beyond] = ages[-1] + (grid[beyond] + 30.0 - ts[-1]) / 86400.0
    values = np.column_stack([cols[n] for n in names] + [age, lights_on(design, age)])
    ghi = clear_sky_ghi(design, age)
    U, W, Ych = obs.arrays([*names, "age_days", "lights"], values, ghi)
    Y = group_means(Ych, obs.groups)
    inputs_ok = np.all(np.column_stack([np.isfinite(cols[n]) for n in need] + [np.ones(grid.size, bool)]), axis=1)
    n_per = HORIZON + 1
    keep, x0 = [], []
    for k, i in enumerate(starts):
        rows = slice(k * n_per, (k + 1) * n_per)
        if not inputs_ok[rows][:HORIZON].all():
            skipped["missing inputs"] += 1
            continue
        if np.isfinite(Y[rows][1:]).mean() < 0.5:
            skipped["missing measurements"] += 1
            continue
        keep.append(k)
        x0.append([float(snaps[i]["state"][n]) for n in T.STATE_NAMES])
    if not keep:
        return FarmWindows(farm, None, t0, t0, len(snaps), skipped)
    idx = np.array(keep)
    U3 = U.reshape(-1, n_per, T.NU)[idx]
    W3 = W.reshape(-1, n_per, T.NW)[idx]
    Y3 = Y.reshape(-1, n_per, T.NYG)[idx]
    origin = (ts[np.array(starts)[idx]] // 60.0).astype(np.int64)  # absolute minutes: days are calendar days
    win = Windows(
        x0=np.array(x0),
        U=np.ascontiguousarray(U3[:, :HORIZON]),
        W=np.ascontiguousarray(W3[:, :HORIZON]),
        Y=np.ascontiguousarray(Y3[:, 1:]),  # the state after k+1 steps against minute k+1's mean
        ctx=np.zeros((idx.size, K.N_CTX)),
        origin=origin,
        meta={"horizon": HORIZON, "stride": 60, "farm": farm},
    )
    t_from = float(ts[starts[keep[0]]])
    return FarmWindows(farm, win, t_from, float(ts[starts[keep[-1]]]) + 3600.0, len(snaps), skipped)


# ----------------------------------------------------------------------------- the job
@dataclass
class FarmResult:
    farm: str
    version: ModelVersion | None
    update: ParameterUpdate | None
    windows: int
    reason: str = ""  # why no version was registered


def connected_farms(conn: Connection) -> list[str]:
    """Every farm with an edge twin snapshot in the store."""
    r = db.records.c
    q = sa.select(r.farm).where(r.stream == TWIN_STREAM).distinct().order_by(r.farm)
    return list(conn.execute(q).scalars())


def parameter_update(registry: ModelRegistry, farm: str, version: int) -> ParameterUpdate:
    """The ``ParameterUpdate`` offering ``version`` of the registry to ``farm``."""
    data, sha = registry.file_bytes(version)
    return ParameterUpdate(
        farm=farm, update_id=f"residual-v{version}-{sha[:12]}", version=version, sha256=sha, weights=data
    )


def retrain(
    engine: Engine,
    registry_root: str | Path,
    now: float,
    farm_ids: Sequence[str] | None = None,
    days: float = 7.0,
    epochs: int = 100,
    seed: int = 0,
    min_windows: int = 12,
    default_design: HouseDesign | None = None,
) -> list[FarmResult]:
    """Train a residual per blueprint over the last ``days`` of each farm's records (every
    connected farm, or ``farm_ids``), register it per farm and build its ``ParameterUpdate``.
    ``now``: the registry's creation time [s since the epoch]. A blueprint group with fewer
    than ``min_windows`` windows is skipped (its farms' results say why)."""
    _torch_available()
    from flocktwin.twin.training import Windows, train_residual

    if days <= 0 or epochs < 1:
        raise RetrainError("days must be > 0 and epochs >= 1")
    with engine.connect() as conn:
        ids = list(farm_ids) if farm_ids else connected_farms(conn)
        known = set(connected_farms(conn))
        if not ids:
            raise RetrainError("no farm in the store has edge twin snapshots (stream 'twin')")
        missing = [f for f in ids if f not in known]
        if missing:
            raise RetrainError(f"no edge twin snapshots in the store for farm(s) {', '.join(missing)}")
        groups: dict[bytes, tuple[HouseDesign, list[FarmWindows]]] = {}
        for f in ids:
            design = farms.design_of(conn, f) or default_design
            if design is None:
                raise RetrainError(f"farm {f} has no blueprint in the store")
            t1 = readings.last_record_t(conn, f) or now
            fw = farm_windows(conn, f, design, t1 - days * 86400.0, t1)
            key = hashlib.sha256(design.model_dump_json().encode()).digest()
            groups.setdefault(key, (design, []))[1].append(fw)
    out: list[FarmResult] = []
    for design, fws in groups.values():
        usable = [fw for fw in fws if fw.windows is not None]
        n = sum(len(fw.windows) for fw in usable)  # type: ignore[arg-type]
        if n < min_windows:
            why = f"{n} windows from the store, fewer than {min_windows}"
            log.warning("retrain %s: %s", ",".join(fw.farm for fw in fws), why)
            out += [FarmResult(fw.farm, None, None, 0 if fw.windows is None else len(fw.windows), why) for fw in fws]  # type: ignore[arg-type]
            continue
        win = Windows.concat([fw.windows for fw in usable])  # type: ignore[misc]
        p = nominal_params(design)
        heater_kw = design.equipment.heaters.capacity_kw
        res = train_residual(win, p, heater_kw, epochs=epochs, seed=seed, context_dropout=0.0)
        scores = {
            "val_loss": float(res.net.meta["val_loss"]),
            "val_loss_physics": float(res.history[0]["val"]),
            "windows_train": float(res.n_train),
            "windows_val": float(res.n_val),
            "best_epoch": float(res.best_epoch),
            "farms": float(len(usable)),
        }
        res.net.meta |= {"farms": [fw.farm for fw in usable], "source": "cloud store"}
        t_from = min(fw.t_from for fw in usable)
        t_to = max(fw.t_to for fw in usable)
        for fw in fws:
            if fw.windows is None:
                out.append(FarmResult(fw.farm, None, None, 0, f"no usable windows ({fw.skipped})"))
                continue
            reg = ModelRegistry(Path(registry_root) / fw.farm)
            rec = reg.register(res.net, _iso(t_from), _iso(t_to), scores, _iso(now))
            out.append(FarmResult(fw.farm, rec, parameter_update(reg, fw.farm, rec.version), len(fw.windows)))  # type: ignore[arg-type]
            log.info("retrain %s: version %d, %s", fw.farm, rec.version, scores)
    return out


def retrain_store(
    store: str, registry_root: str | Path, farm_ids: Sequence[str] | None = None, **kw: object
) -> list[FarmResult]:
    """:func:`retrain` on the store at ``store`` (a path or URL), now = the machine's clock;
    a store that cannot be opened is a :class:`RetrainError`."""
    import time

    from flocktwin.cloud.store import StoreError, check_store

    try:
        check_store(store)
    except StoreError as exc:
        raise RetrainError(str(exc)) from exc
    engine = db.make_engine(store)
    try:
        with engine.connect() as conn:
            if not sa.inspect(conn).has_table("records"):
                raise RetrainError(f"{store} holds no cloud records (run 'flocktwin cloud' on it first)")
        return retrain(engine, registry_root, time.time(), farm_ids, **kw)  # type: ignore[arg-type]
    finally:
        engine.dispose()


@dataclass
class RetrainSchedule:
    """Weekly (``every_s``) retraining on an injected clock: due when no run has happened
    yet in this process and the registry's newest version (of any farm) is older than
    ``every_s``, or ``every_s`` after the last run."""

    registry_root: Path
    every_s: float = WEEK_S
    last_run: float | None = None

    def newest_created(self) -> float | None:
        root = Path(self.registry_root)
        if not root.exists():
            return None
        created = []
        for sub in root.iterdir():
            if sub.is_dir() and (sub / "index.json").exists():
                v = ModelRegistry(sub).latest()
                if v is not None:
                    created.append(dt.datetime.fromisoformat(v.created).timestamp())
        return max(created) if created else None

    def due(self, now: float) -> bool:
        last = self.last_run if self.last_run is not None else self.newest_created()
        return last is None or now - last >= self.every_s
