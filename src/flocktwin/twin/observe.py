"""From the plant contract's measurement stream to the twin's u, w and y arrays.

The twin sees the house only through measurements: positions for u, outdoor sensors,
the weather service's irradiance, flock age and lights for w, the climate and gas
channels for y.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from flocktwin.config.models import HouseConfig
from flocktwin.twin import layout as T
from flocktwin.twin.params import ross_weight_table


def humidity_ratio_g_kg(t_c: np.ndarray, rh_pct: np.ndarray, p_pa: float) -> np.ndarray:
    """Humidity ratio from T and RH (Magnus saturation pressure). [g/kg]"""
    ps = 610.94 * np.exp(17.625 * t_c / (t_c + 243.04))
    pw = 0.01 * rh_pct * ps
    return 621.945 * pw / (p_pa - pw)


def wet_bulb_stull(t_c: np.ndarray, rh_pct: np.ndarray) -> np.ndarray:
    """Wet-bulb temperature, Stull (2011) J. Appl. Meteor. Climatol. 50:2267 (±0.3 K). [°C]"""
    rh = np.clip(rh_pct, 5.0, 99.0)
    return (
        t_c * np.arctan(0.151977 * np.sqrt(rh + 8.313659))
        + np.arctan(t_c + rh)
        - np.arctan(rh - 1.676331)
        + 0.00391838 * rh**1.5 * np.arctan(0.023101 * rh)
        - 4.686035
    )


@dataclass(frozen=True)
class Observer:
    """Column mapping from measurement names to the twin's arrays."""

    channels: tuple[str, ...]
    groups: np.ndarray
    positions: np.ndarray
    heater_kw: float
    p_pa: float
    dark_factor: float
    dark_hours: np.ndarray

    @classmethod
    def for_config(cls, cfg: HouseConfig, names: Sequence[str], p_pa: float = 101325.0) -> Observer:
        chans, groups, pos = [], [], []
        where = {
            "temp_": cfg.sensors.climate_positions_m,
            "rh_": cfg.sensors.climate_positions_m,
            "co2_": cfg.sensors.gas_positions_m,
            "nh3_": cfg.sensors.gas_positions_m,
        }
        for g, prefix in enumerate(T.GROUP_PREFIX):
            for n in names:
                if n.startswith(prefix) and n != "rh_out":
                    chans.append(n)
                    groups.append(g)
                    pos.append(where[prefix][int(n.rsplit("_", 1)[1]) - 1])
        dark = np.zeros(71)
        for d0, hrs in cfg.flock.lighting:
            dark[d0:] = hrs
        return cls(
            channels=tuple(chans),
            groups=np.array(groups, dtype=np.int64),
            positions=np.array(pos, dtype=float),
            heater_kw=cfg.equipment.heaters.capacity_kw,
            p_pa=p_pa,
            dark_factor=cfg.flock.dark_activity_factor,
            dark_hours=dark,
        )

    def arrays(
        self, names: Sequence[str], values: np.ndarray, ghi: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(U, W, Y) for the samples ``values`` (rows) with columns ``names``."""
        col = _columns(tuple(names))
        v = values
        n = v.shape[0]
        U = np.zeros((n, T.NU))
        U[:, T.U_SW] = v[:, col["pos_fan_sidewall"]] / 100.0
        U[:, T.U_TU] = v[:, col["pos_fan_tunnel"]] / 100.0
        U[:, T.U_IN] = v[:, col["pos_inlet"]] / 100.0
        U[:, T.U_HT] = v[:, col["pos_heater"]]
        U[:, T.U_PAD] = v[:, col["pos_pad"]] / 100.0
        t_out = v[:, col["t_out"]]
        rh_out = v[:, col["rh_out"]]
        # a lost outdoor sensor holds its last good value (the twin needs a disturbance)
        t_out = _ffill(t_out, 5.0)
        rh_out = _ffill(rh_out, 70.0)
        W = np.zeros((n, T.NW))
        W[:, T.W_TOUT] = t_out
        W[:, T.W_WOUT] = humidity_ratio_g_kg(t_out, rh_out, self.p_pa)
        W[:, T.W_TWB] = wet_bulb_stull(t_out, rh_out)
        W[:, T.W_GHI] = ghi
        age = v[:, col["age_days"]]
        W[:, T.W_AGE] = age
        dh = self.dark_hours[np.clip(age.astype(int), 0, 70)]
        mean = ((24.0 - dh) + dh * self.dark_factor) / 24.0
        W[:, T.W_ACT] = np.where(v[:, col["lights"]] > 0.5, 1.0, self.dark_factor) / mean
        Y = v[:, [col[c] for c in self.channels]]
        return U, W, Y


@lru_cache(maxsize=16)
def _columns(names: tuple[str, ...]) -> dict[str, int]:
    return {n: i for i, n in enumerate(names)}


def _ffill(a: np.ndarray, default: float) -> np.ndarray:
    out = a.copy()
    bad = ~np.isfinite(out)
    if not bad.any():
        return out
    idx = np.where(~bad, np.arange(len(out)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = out[idx]
    out[~np.isfinite(out)] = default
    return out


def initial_state(Y: np.ndarray, groups: np.ndarray, W: np.ndarray, p: np.ndarray, birds: float) -> np.ndarray:
    """A first state estimate from the first samples: measured means, expected weight,
    unit multipliers and the Wheeler (2006) NH3 emission for the age."""
    x = np.zeros(T.NX)
    y0 = np.array([np.nanmean(Y[:60, groups == g]) for g in range(T.NYG)])
    age = float(W[0, T.W_AGE])
    x[T.X_TA] = y0[T.Y_T]
    x[T.X_TW] = 0.5 * (y0[T.Y_T] + W[0, T.W_TOUT])
    x[T.X_CO2] = y0[T.Y_CO2]
    x[T.X_NH3] = y0[T.Y_NH3]
    x[T.X_W] = float(humidity_ratio_g_kg(np.array(y0[T.Y_T]), np.array(y0[T.Y_RH]), p[T.P_PATM]))
    x[T.X_M] = float(np.interp(age, np.arange(71.0), ross_weight_table()))
    x[T.X_MET] = 1.0
    x[T.X_UA] = 1.0
    x[T.X_VE] = 1.0
    x[T.X_GN] = 0.031 * max(age, 1.0) * birds / 86400.0
    return x


def start_ekf(obs: Observer, Y: np.ndarray, W: np.ndarray, p: np.ndarray, birds: float):
    """An EKF with the default tuning, started from the first samples of a stream."""
    from flocktwin.twin.ekf import EKF, default_noise

    tn = default_noise()
    x = np.concatenate([initial_state(Y, obs.groups, W, p, birds), np.zeros(T.NYG)])
    return EKF(
        x=x,
        P=tn.P0.copy(),
        p=p,
        Qd=tn.Qd,
        R=tn.R,
        R_gate=tn.R_gate,
        tau_b=tn.tau_b,
        groups=obs.groups,
        pos=obs.positions,
    )
