"""The hidden as-built house: drawn from the blueprint with the scenario's hidden seed.

A real integrator knows the drawings, never the house as built: insulation is wet or
compressed, fans are slowed by dirty shutters and slipping belts, pads scale up, heaters
wear, the soil and the litter are what they are, and the flock's heat production and
growth vary between flocks. :func:`draw_as_built` turns a scenario into the house the
testbed simulates; the draw is reachable only through the oracle. The ranges and their
sources are in :class:`~flocktwin.config.models.AsBuiltConfig` and docs/testbed.md.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import ValidationError

from flocktwin.config.models import HouseConfig

# the factors that are not a field of the scenario: applied by the kernel parameters
KERNEL_FACTORS = ("heater_output_factor", "growth_factor")
# drawn per flock (scenario seed); every other range is the house's (house seed)
FLOCK_DRAWS = (
    "litter_initial_moisture_wb",
    "bird_heat_factor",
    "growth_factor",
    "dark_activity_factor",
    "co2_outdoor_ppm",
)


@dataclass(frozen=True)
class AsBuilt:
    """The house as built: the scenario with its drawn values, and the draws themselves.

    cfg: the as-built scenario (blueprint fields changed where the house departs from them);
    draws: every drawn value by the name of its ``AsBuiltConfig`` range (factors [-] or the
    range's unit); heater_output_factor, growth_factor: the two draws the kernel applies."""

    cfg: HouseConfig
    draws: dict[str, float] = field(default_factory=dict)
    heater_output_factor: float = 1.0
    growth_factor: float = 1.0


def draw_as_built(cfg: HouseConfig, house_rng: np.random.Generator, flock_rng: np.random.Generator) -> AsBuilt:
    """The as-built house of scenario ``cfg`` (``cfg.asbuilt.mode == "exact"``: the blueprint).

    house_rng draws the house (envelope, equipment, floor), flock_rng the flock and its
    litter, so that two flocks in one house share the first and not the second."""
    ab = cfg.asbuilt
    if ab.mode == "exact":
        return AsBuilt(cfg=cfg)
    names = [n for n in type(ab).model_fields if n not in ("mode", "house_seed")]
    # one uniform per range, in declaration order within each stream, so adding a range at
    # the end keeps the others
    d: dict[str, float] = {}
    for rng, group in (
        (house_rng, [n for n in names if n not in FLOCK_DRAWS]),
        (flock_rng, [n for n in names if n in FLOCK_DRAWS]),
    ):
        u = rng.uniform(0.0, 1.0, len(group))
        for n, x in zip(group, u, strict=True):
            lo, hi = getattr(ab, n)
            d[n] = float(lo + (hi - lo) * x)
    env, fl, eq, fk = cfg.envelope, cfg.floor, cfg.equipment, cfg.flock
    envelope = env.model_copy(
        update={
            "ceiling_rsi": env.ceiling_rsi * d["ceiling_rsi_factor"],
            "wall_rsi": env.wall_rsi * d["wall_rsi_factor"],
            "curtain_rsi": env.curtain_rsi * d["curtain_rsi_factor"],
            "leakage_area_m2": env.leakage_area_m2 * d["leakage_factor"],
            "ceiling_heat_capacity_kj_m2k": env.ceiling_heat_capacity_kj_m2k * d["heat_capacity_factor"],
            "wall_heat_capacity_kj_m2k": env.wall_heat_capacity_kj_m2k * d["heat_capacity_factor"],
            "roof_solar_absorptance": d["solar_absorptance"],
            "mixing_flow_m3_s": env.mixing_flow_m3_s * d["mixing_factor"],
        }
    )
    floor = fl.model_copy(
        update={
            "soil_conductivity_w_mk": d["soil_conductivity_w_mk"],
            "soil_heat_capacity_mj_m3k": d["soil_heat_capacity_mj_m3k"],
            "litter_depth_m": fl.litter_depth_m * d["litter_depth_factor"],
            "litter_initial_moisture_wb": d["litter_initial_moisture_wb"],
            "litter_conductivity_w_mk": d["litter_conductivity_w_mk"],
        }
    )

    def fans(g, f: float):
        return g.model_copy(update={"free_air_flow_m3_s": g.free_air_flow_m3_s * f})

    equipment = eq.model_copy(
        update={
            "sidewall_fans": fans(eq.sidewall_fans, d["sidewall_fan_capacity_factor"]),
            "tunnel_fans": fans(eq.tunnel_fans, d["tunnel_fan_capacity_factor"]),
            "pads": eq.pads.model_copy(
                update={"saturation_efficiency": eq.pads.saturation_efficiency * d["pad_efficiency_factor"]}
            ),
            "hrv": eq.hrv.model_copy(update={"effectiveness": eq.hrv.effectiveness * d["hrv_effectiveness_factor"]}),
        }
    )
    flock = fk.model_copy(
        update={"heat_scale": fk.heat_scale * d["bird_heat_factor"], "dark_activity_factor": d["dark_activity_factor"]}
    )
    weather = cfg.weather.model_copy(update={"co2_outdoor_ppm": d["co2_outdoor_ppm"]})
    built = cfg.model_copy(
        update={"envelope": envelope, "floor": floor, "equipment": equipment, "flock": flock, "weather": weather}
    )
    try:  # a user's range may leave a field's limits: say which
        built = HouseConfig.model_validate(built.model_dump())
    except ValidationError as exc:
        bad = "; ".join(f"{'.'.join(str(x) for x in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"asbuilt: the drawn house leaves the configuration limits ({bad})") from exc
    return AsBuilt(
        cfg=built,
        draws=d,
        heater_output_factor=d["heater_output_factor"],
        growth_factor=d["growth_factor"],
    )
