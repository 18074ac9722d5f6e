"""The controller contract that flocktwin benchmarks.

A controller is a class with ``reset(context)`` and ``step(t_s, y) -> u``:

- ``t_s``: seconds since placement; ``y``: the latest measurements by name (NaN where a
  sensor gave no sample), exactly as listed in ``context.spec.measurements``;
- it returns inputs by name (``context.spec.inputs``); names left out keep their last
  command. Values outside the limits are clipped by the plant and counted;
- optionally ``observe(block)`` receives every sample between two steps.

``control_interval_s`` says how often the simulator calls ``step``. Select your own with
``flocktwin simulate --controller package.module:Class``.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flocktwin.config.models import EquipmentConfig, FlockConfig, GeometryConfig, HouseConfig, WelfareConfig
from flocktwin.testbed.interface import InterfaceSpec, Measurements


class ControllerError(ValueError):
    """A controller could not be found, built, or returned an invalid command."""


class WeatherService(Protocol):
    """What a farm gets from a weather provider (site constants, nowcast, forecasts)."""

    pressure_pa: float
    annual_mean_c: float

    def irradiance(self, t_s: np.ndarray) -> np.ndarray:
        """Global horizontal irradiance nowcast at t_s [s after placement]. [W/m²]"""
        ...

    def forecast(self, issued_s: float, t_s: np.ndarray) -> np.ndarray:
        """(n, 3) forecast of outdoor temperature [°C], RH [%], GHI [W/m²] at t_s."""
        ...


@dataclass(frozen=True)
class ControllerContext:
    """What a controller may know besides its measurements: the contract and the house's
    design data (what an integrator reads off the blueprints and equipment sheets).

    ``design`` is the full house description for model-based controllers; they may read
    its geometry, envelope, floor, equipment, flock, sensor positions and welfare rules,
    as a commissioning engineer would, and nothing that describes the plant's hidden
    state (sensor faults and noise draws stay the testbed's). ``weather`` is the weather
    service, when one is connected."""

    spec: InterfaceSpec
    geometry: GeometryConfig
    equipment: EquipmentConfig
    flock: FlockConfig
    welfare: WelfareConfig
    design: HouseConfig | None = None
    weather: WeatherService | None = None


def controller_context(house: object, weather: WeatherService | None = None) -> ControllerContext:
    """The context of a plant that exposes ``spec`` and its design ``cfg`` (a testbed house,
    or later the gateway's view of a real barn): never its state."""
    c = house.cfg  # type: ignore[attr-defined]
    return ControllerContext(
        spec=house.spec,  # type: ignore[attr-defined]
        geometry=c.geometry,
        equipment=c.equipment,
        flock=c.flock,
        welfare=c.welfare,
        design=c,
        weather=weather,
    )


class Controller(ABC):
    """Base class for controllers; see the module docstring for the contract."""

    control_interval_s: float = 60.0

    def reset(self, context: ControllerContext) -> None:  # noqa: B027 - optional hook
        """Called once before the first step."""

    def observe(self, block: Measurements) -> None:  # noqa: B027 - optional hook
        """Every sample since the previous call, before ``step`` (for estimators that run
        at the sensor rate, e.g. a 1-Hz EKF). The default ignores them."""

    @abstractmethod
    def step(self, t_s: float, y: Mapping[str, float]) -> dict[str, float]:
        """Return the inputs to apply now."""


BUILTIN = {
    "rbc": "flocktwin.control.rbc:ReferenceRBC",
    "curve": "flocktwin.control.curve:CurveController",
    "mpc": "flocktwin.control.mpc_controller:MPCController",
}


def load_controller(ref: str, control: object | None = None) -> Controller:
    """Build a controller from a built-in name (``rbc``) or ``package.module:Class``.

    ``control`` (a ``ControlConfig``) configures the built-in MPC; other controllers
    refuse it rather than ignore it."""
    if control is not None:
        if ref != "mpc":
            raise ControllerError(f"a control configuration applies to the 'mpc' controller, not {ref!r}")
        from flocktwin.control.mpc_controller import MPCController

        return MPCController(control)  # type: ignore[arg-type]
    target = BUILTIN.get(ref, ref)
    if ":" not in target:
        raise ControllerError(
            f"controller {ref!r}: use a built-in name ({', '.join(BUILTIN)}) or 'package.module:Class'"
        )
    mod_name, cls_name = target.split(":", 1)
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ControllerError(f"controller {ref!r}: cannot import module {mod_name!r}: {exc}") from exc
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise ControllerError(f"controller {ref!r}: module {mod_name!r} has no {cls_name!r}")
    obj = cls()
    if not callable(getattr(obj, "step", None)):
        raise ControllerError(f"controller {ref!r}: {cls_name} has no step(t_s, y) method")
    return obj
