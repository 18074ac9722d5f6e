"""The testbed house: the truth model behind the benchmark contract.

>>> house = make_house(load_preset("default"))
>>> y = house.advance({"heater": 200.0, "fan_sidewall": 10.0}, 60.0)
>>> y.latest()["temp_1"]            # what a controller sees
>>> house.oracle().kpis()           # what only scoring code may read

The house is drawn as built from the scenario's blueprint with the scenario's hidden
seed (:mod:`flocktwin.testbed.asbuilt`). Its public surface is the contract (``spec``,
``t``, ``advance``) and the blueprint (``design``); everything else is private and read
by scoring code through :meth:`House.oracle`.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np
import pandas as pd

from flocktwin.config.models import HouseConfig, HouseDesign
from flocktwin.interface import (
    ClipEvent,
    InterfaceSpec,
    Measurements,
    Signal,
    validate_inputs,
)
from flocktwin.testbed import layout as L
from flocktwin.testbed.asbuilt import AsBuilt, draw_as_built
from flocktwin.testbed.kernel import run_kernel
from flocktwin.testbed.kpis import KpiInputs, compute_kpis
from flocktwin.testbed.params import (
    KernelParams,
    build_params,
    fault_table,
    sensor_biases,
    sensor_channels,
)
from flocktwin.testbed.physics.prng import seed_state
from flocktwin.testbed.physics.psychro import humidity_ratio, relative_humidity
from flocktwin.testbed.weather import Weather, load_weather

log = logging.getLogger(__name__)

INPUT_NAMES = ("fan_sidewall", "fan_tunnel", "inlet", "heater", "pad")
QUEUE_CAP = 1024
MAX_CLIP_EVENTS = 10_000


def interface_spec(cfg: HouseConfig) -> InterfaceSpec:
    eq = cfg.equipment
    cap = eq.heaters.capacity_kw
    inputs = (
        Signal(
            "fan_sidewall",
            "%",
            0.0,
            100.0,
            f"Side-wall (minimum-ventilation) fan capacity commanded; {eq.sidewall_fans.count} "
            "fans, the last one speed-trimmed",
        ),
        Signal(
            "fan_tunnel",
            "%",
            0.0,
            100.0,
            f"Tunnel fan capacity commanded; {eq.tunnel_fans.count} fans; the tunnel curtain opens with the fans",
        ),
        Signal("inlet", "%", 0.0, 100.0, "Side-wall inlet opening"),
        Signal("heater", "kW", 0.0, cap, "Heat output requested (brooders first, then forced-air)"),
        Signal("pad", "%", 0.0, 100.0, "Evaporative pad pump sections running"),
    )
    meas: list[Signal] = []
    in_house = (L.S_TEMP, L.S_RH, L.S_CO2, L.S_NH3)
    for name, kind, x, unit, noise in sensor_channels(cfg):
        assert noise is not None
        desc = (
            f"sensor at {x:.0f} m from the pad end"
            if kind in in_house
            else {L.S_TOUT: "outdoor temperature", L.S_RHOUT: "outdoor humidity", L.S_DP: "house static pressure"}[kind]
        )
        meas.append(Signal(name, unit, noise.range_min, noise.range_max, desc))
    for s in inputs:
        meas.append(Signal(f"pos_{s.name}", s.unit, s.min, s.max, f"position feedback: {s.name}"))
    meas.append(Signal("lights", "-", 0.0, 1.0, "Lighting program: 1 light, 0 dark"))
    meas.append(Signal("age_days", "d", 0.0, 70.0, "Flock age from the placement record"))
    return InterfaceSpec(inputs=inputs, measurements=tuple(meas))


class House:
    """A broiler house under simulation. Only :meth:`advance`, :attr:`t`, :attr:`spec` and
    :attr:`design` are public; truth is read through :meth:`oracle`."""

    def __init__(
        self, cfg: HouseConfig, weather: Weather, rng: np.random.Generator, built: AsBuilt | None = None
    ) -> None:
        self._built = built if built is not None else AsBuilt(cfg=cfg)
        self._scenario = cfg
        self.design: HouseDesign = cfg.design_view()
        cfg = self._built.cfg  # the house as built from here on
        self._cfg = cfg
        self._weather = weather
        self._rng = rng
        self.spec = interface_spec(self._scenario)  # the contract follows the blueprint's ratings
        self._names = tuple(s.name for s in self.spec.measurements)
        self._P: KernelParams = build_params(
            cfg,
            weather.pressure_pa,
            weather.annual_mean_c,
            rng,
            heater_output_factor=self._built.heater_output_factor,
            growth_factor=self._built.growth_factor,
        )
        P = self._P
        nz = P.nz
        self._nch = len(sensor_channels(cfg))
        self._faults = fault_table(cfg)
        self._stuck = np.full(self._faults.shape[0], np.nan)
        sc = cfg.scenario
        t_in = sc.initial_indoor_c
        t_out = float(weather.hourly[0, 0])
        w_out = float(weather.hourly[0, 2])
        Z = np.zeros((L.NZS, nz))
        Z[L.TA] = t_in
        Z[L.TC] = 0.7 * t_in + 0.3 * t_out
        Z[L.TW] = 0.7 * t_in + 0.3 * t_out
        Z[L.TL] = t_in - 1.0
        Z[L.TG] = 0.5 * (t_in + weather.annual_mean_c)
        Z[L.HW] = max(w_out, float(humidity_ratio(t_in, 40.0, P.p_atm)))
        Z[L.CO2] = 600.0
        mc = cfg.floor.litter_initial_moisture_wb
        Z[L.LW] = P.litter_dry_kg * mc / (1.0 - mc)
        Z[L.LD] = P.litter_dry_kg
        if cfg.floor.built_up_litter:
            Z[L.UN] = cfg.floor.initial_uric_n_g_m2 * P.zone_floor / 1000.0
            Z[L.TN] = cfg.floor.initial_tan_g_m2 * P.zone_floor / 1000.0
        Z[L.OCC] = 1.0 / nz
        self._Z = Z
        G = np.zeros(L.NG)
        G[L.G_MASS] = P.weight_g[0] / 1000.0
        G[L.G_ALIVE] = P.birds_placed
        G[L.G_CLUSTER] = 0.5
        self._G = G
        self._pos = np.zeros(L.NA)
        self._tgt = np.zeros(L.NA)
        self._qt = np.zeros((L.NA, QUEUE_CAP))
        self._qv = np.zeros((L.NA, QUEUE_CAP))
        self._qhead = np.zeros(L.NA, dtype=np.int64)
        self._qtail = np.zeros(L.NA, dtype=np.int64)
        self._delays = np.array(
            [
                cfg.equipment.sidewall_fans.delay_s,
                cfg.equipment.tunnel_fans.delay_s,
                cfg.equipment.inlets.delay_s,
                cfg.equipment.heaters.delay_s,
                0.0,
            ]
        )
        self._span = np.array([s.max - s.min for s in self.spec.inputs])
        self._min = np.array([s.min for s in self.spec.inputs])
        self._cmd = np.zeros(L.NA)
        self._fc = np.zeros(L.NFC)
        self._slow = np.zeros((6, nz))
        self._rs = seed_state(rng)
        self._rc = np.zeros(2)
        self._bias = sensor_biases(cfg, rng)
        self._sens_y = np.zeros(self._nch)
        self._init_sensor_state()
        n_log = int(np.ceil(sc.days * 86400.0 / sc.log_interval_s)) + 2
        self._log_cols = L.log_columns(nz)
        self._log_out = np.full((n_log, len(self._log_cols)), np.nan)
        self._log_sum = np.zeros(len(self._log_cols) - 1)
        self._kpi = np.zeros(L.NK)
        self._bal = np.zeros(L.NB)
        self._actuation_changes = 0
        self._actuation_travel = np.zeros(L.NA)
        self._clip_events: list[ClipEvent] = []
        self._clip_count = 0
        self._meas_buf = np.zeros((0, 0))

    @property
    def clip_count(self) -> int:
        """Input commands the plant clipped to their limits (part of the contract). [-]"""
        return self._clip_count

    @property
    def clip_events(self) -> tuple[ClipEvent, ...]:
        """The clipped commands (the first ``MAX_CLIP_EVENTS``)."""
        return tuple(self._clip_events)

    # ------------------------------------------------------------------ contract
    @property
    def t(self) -> float:
        """Seconds since placement. [s]"""
        return float(self._G[L.G_T])

    def advance(self, u: Mapping[str, float], dt: float) -> Measurements:
        """Apply inputs ``u`` (missing names keep their last command), clip each to its
        limits (recording a :class:`ClipEvent`), and simulate ``dt`` seconds.

        Returns every sensor sample taken in the interval.
        """
        validate_inputs(self.spec, u)
        P = self._P
        n_steps = round(dt / P.dt)
        if n_steps < 1 or abs(n_steps * P.dt - dt) > 1e-6 * max(dt, 1.0):
            raise ValueError(f"dt={dt} s must be a positive multiple of the plant step {P.dt} s")
        horizon = self._cfg.scenario.days * 86400.0 + 86400.0
        if self.t + dt > horizon:
            raise ValueError(f"advance beyond the weather horizon ({horizon / 86400:.1f} d)")
        t = self.t
        for i, sig in enumerate(self.spec.inputs):
            if sig.name not in u:
                continue
            req = float(u[sig.name])
            val = min(max(req, sig.min), sig.max)
            if val != req:
                self._clip_count += 1
                if len(self._clip_events) < MAX_CLIP_EVENTS:
                    self._clip_events.append(ClipEvent(t, sig.name, req, val))
            frac = (val - sig.min) / self._span[i] if self._span[i] > 0 else 0.0
            if frac != self._cmd[i]:
                if abs(frac - self._cmd[i]) > 0.005:
                    self._actuation_changes += 1
                self._actuation_travel[i] += abs(frac - self._cmd[i])
                self._cmd[i] = frac
                self._enqueue(i, t + self._delays[i], frac)
        n_rows_max = n_steps // P.sample_every + 1
        width = self._nch + 1 + L.NA + 1
        if self._meas_buf.shape[0] < n_rows_max or self._meas_buf.shape[1] != width:
            self._meas_buf = np.zeros((n_rows_max, width))
        n = run_kernel(
            P,
            self._weather.hourly,
            self._Z,
            self._G,
            self._pos,
            self._tgt,
            self._qt,
            self._qv,
            self._qhead,
            self._qtail,
            self._sens_y,
            self._bias,
            self._stuck,
            self._faults,
            n_steps,
            self._rs,
            self._rc,
            self._meas_buf,
            self._log_sum,
            self._log_out,
            self._kpi,
            self._bal,
            self._fc,
            self._slow,
        )
        return self._measurements(self._meas_buf[:n])

    def _enqueue(self, a: int, t_act: float, frac: float) -> None:
        if self._qtail[a] - self._qhead[a] >= QUEUE_CAP:
            raise RuntimeError(
                f"actuator {INPUT_NAMES[a]}: more than {QUEUE_CAP} commands pending "
                "inside the dead time; command less often"
            )
        k = self._qtail[a] % QUEUE_CAP
        self._qt[a, k] = t_act
        self._qv[a, k] = frac
        self._qtail[a] += 1

    def _measurements(self, raw: np.ndarray) -> Measurements:
        nch = self._nch
        out = np.empty((raw.shape[0], nch + L.NA + 2))
        out[:, :nch] = raw[:, :nch]
        out[:, nch : nch + L.NA] = self._min + raw[:, nch + 1 : nch + 1 + L.NA] * self._span
        out[:, nch + L.NA] = raw[:, nch + 1 + L.NA]
        out[:, nch + L.NA + 1] = raw[:, nch] / 86400.0
        return Measurements(names=self._names, t=raw[:, nch].copy(), values=out)

    def _init_sensor_state(self) -> None:
        for c, (_name, kind, _x, _u, _n) in enumerate(sensor_channels(self._cfg)):
            z = int(self._P.sensor_zone[c])
            self._sens_y[c] = {
                L.S_TEMP: self._Z[L.TA, z],
                L.S_RH: float(relative_humidity(self._Z[L.TA, z], self._Z[L.HW, z], self._P.p_atm)),
                L.S_CO2: self._Z[L.CO2, z],
                L.S_NH3: self._Z[L.NH3, z],
                L.S_TOUT: self._weather.hourly[0, 0],
                L.S_RHOUT: self._weather.hourly[0, 1],
                L.S_DP: 0.0,
            }[kind]

    def oracle(self) -> Oracle:
        """Read access to the true state, for scoring code only."""
        return Oracle(self)


class Oracle:
    """Truth view of a :class:`House` for scoring code: state, logs, KPIs, conservation
    accounts, the as-built draw and the kernel parameters. Controllers never get one."""

    def __init__(self, house: House) -> None:
        self._h = house

    def zone_state(self) -> pd.DataFrame:
        return pd.DataFrame(self._h._Z.T.copy(), columns=list(L.ZONE_STATE_NAMES))

    def flock(self) -> dict[str, float]:
        G = self._h._G
        return {
            "body_mass_g": G[L.G_MASS] * 1000.0,
            "birds_alive": G[L.G_ALIVE],
            "dead": G[L.G_DEAD],
            "activity": 1.0 + G[L.G_ACT],
            "cluster_index": G[L.G_CLUSTER],
            "panting_index": G[L.G_PANT],
            "feed_kg": G[L.G_FEED],
        }

    def occupancy(self) -> np.ndarray:
        """Share of the flock in each zone. [-]"""
        return self._h._Z[L.OCC].copy()

    def log(self) -> pd.DataFrame:
        """Truth time series at the log interval (means over each interval)."""
        h = self._h
        n = int(h._G[L.G_LOG_I])
        return pd.DataFrame(h._log_out[: min(n, h._log_out.shape[0])].copy(), columns=h._log_cols)

    def config(self) -> HouseConfig:
        """The scenario as built (blueprint values replaced by their drawn as-built values)."""
        return self._h._cfg

    def as_built(self) -> dict[str, float]:
        """The drawn as-built values by the name of their range (empty in ``exact`` mode)."""
        return dict(self._h._built.draws)

    def params(self) -> KernelParams:
        """The truth kernel's parameters."""
        return self._h._P

    def weather(self) -> Weather:
        """The true weather the house runs on."""
        return self._h._weather

    def airflow(self) -> dict[str, float]:
        """The airflow network's last solution: flows [m³/s] and static pressure [Pa]."""
        fc = self._h._fc
        return {
            "sidewall_m3_s": float(fc[L.FC_QSW]),
            "tunnel_m3_s": float(fc[L.FC_QTU]),
            "side_inlets_m3_s": float(fc[L.FC_QSIDE]),
            "tunnel_inlet_m3_s": float(fc[L.FC_QTUN]),
            "static_pa": float(fc[L.FC_DP]),
        }

    def accumulators(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the KPI (layout ``K_*``) and closure (``B_*``) accumulators."""
        return self._h._kpi.copy(), self._h._bal.copy()

    def storage(self) -> dict[str, float]:
        """Conserved quantities held in the house now (energy relative to 0 °C)."""
        P, Z = self._h._P, self._h._Z
        energy = float(
            np.sum(
                P.c_air * Z[L.TA]
                + P.c_roof * Z[L.TC]
                + P.c_wall * Z[L.TW]
                + P.c_litter * Z[L.TL]
                + P.c_ground * Z[L.TG]
            )
        )
        water = float(np.sum(P.rho * P.zone_volume * Z[L.HW] + Z[L.LW]))
        co2 = float(np.sum(P.zone_volume * Z[L.CO2] * 1e-6))
        nh3 = float(np.sum(P.zone_volume * Z[L.NH3] * 1e-6))
        litter_n = float(np.sum(Z[L.UN] + Z[L.TN] + Z[L.BN]))
        return {"energy_j": energy, "water_kg": water, "co2_m3": co2, "nh3_m3": nh3, "litter_n_kg": litter_n}

    def balances(self) -> dict[str, float]:
        b = self._h._bal
        return {
            "energy_in_j": float(
                b[L.B_E_VENT]
                + b[L.B_E_BIRD]
                + b[L.B_E_HEAT]
                + b[L.B_E_ROOF]
                + b[L.B_E_WALL]
                + b[L.B_E_END]
                + b[L.B_E_DEEP]
                + b[L.B_E_EVAP]
                + b[L.B_E_COND]
            ),
            "water_in_kg": float(b[L.B_W_VENT] + b[L.B_W_BIRD] + b[L.B_W_COMB] + b[L.B_W_LITTER_IN]),
            "co2_in_m3": float(b[L.B_C_VENT] + b[L.B_C_SRC]),
            "nh3_in_m3": float(b[L.B_N_VENT] + b[L.B_N_EMIT_M3]),
            "litter_n_in_kg": float(b[L.B_N_EXCR] - b[L.B_N_EMIT_KGN]),
            "energy_terms": {k: float(b[getattr(L, k)]) for k in dir(L) if k.startswith("B_E_")},
        }

    def kpis(self) -> dict[str, float]:
        """The cycle's KPIs so far (the keys of ``kpis.json``)."""
        h = self._h
        return compute_kpis(
            KpiInputs(
                kpi=h._kpi,
                G=h._G,
                log=self.log(),
                cfg=h._scenario,
                floor_area_m2=h.design.floor_area_m2,
                lhv_j_kg=h._P.lhv,
                actuation_changes=h._actuation_changes,
                actuation_travel=h._actuation_travel,
                clip_count=h._clip_count,
            )
        )


def make_house(cfg: HouseConfig, seed: int | None = None) -> House:
    """Build the as-built house and its weather from one seed (defaults to
    ``cfg.scenario.seed``): weather, plant noise and the as-built draw are independent
    streams of it, so ``asbuilt.mode = "exact"`` keeps the weather and the noise."""
    s = cfg.scenario.seed if seed is None else seed
    root = np.random.default_rng(s)
    w_rng, h_rng, f_rng = root.spawn(3)
    hs = cfg.asbuilt.house_seed
    # the house's own stream: a seed of its own, or the scenario seed's (not the flock stream)
    house_rng = np.random.default_rng(np.random.SeedSequence([s if hs is None else hs, 0x40115E]))
    weather = load_weather(cfg.weather, cfg.geometry, cfg.scenario.start, cfg.scenario.days, w_rng)
    return House(cfg, weather, h_rng, draw_as_built(cfg, house_rng, f_rng))
