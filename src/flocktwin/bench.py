"""Benchmarks behind ``flocktwin bench``. They measure; tests never time anything."""

from __future__ import annotations

import os
import platform
import time

from flocktwin.config import load_preset
from flocktwin.testbed.house import make_house


def _machine() -> dict[str, object]:
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count() or 0,
    }


def bench_plant(days: float = 42.0, chunk_s: float = 3600.0, seed: int = 1) -> dict[str, float]:
    """Simulate ``days`` at the default 1-s step with all 21 sensors sampled at 1 Hz.

    Inputs are held at a minimum-ventilation/heating point and re-sent every ``chunk_s``;
    the first call (numba compile or cache load) is timed separately.
    """
    cfg = load_preset("default", {"scenario": {"days": days, "seed": seed}})
    t0 = time.perf_counter()
    house = make_house(cfg)
    u = {"fan_sidewall": 10.0, "inlet": 15.0, "heater": 120.0}
    house.advance(u, 1.0)
    setup = time.perf_counter() - t0
    total = days * 86400.0
    t1 = time.perf_counter()
    n_samples = 0
    while house.t < total - 0.5:
        y = house.advance(u, min(chunk_s, total - house.t))
        n_samples += y.values.shape[0]
    wall = time.perf_counter() - t1
    sim = house.t - 1.0
    steps = sim / cfg.scenario.step_s
    return {
        "simulated_days": sim / 86400.0,
        "plant_step_s": cfg.scenario.step_s,
        "sensor_channels": float(house.spec.measurements.__len__()),
        "sensor_samples": float(n_samples),
        "wall_s": wall,
        "real_time_factor": sim / wall,
        "us_per_step": 1e6 * wall / steps,
        "setup_and_compile_s": setup,
        "goal_wall_s": 10.0 * days / 42.0,
        "meets_goal": float(wall <= 10.0 * days / 42.0),
        **{k: float(v) if isinstance(v, int) else 0.0 for k, v in _machine().items() if k == "cpu_count"},
    }
