"""The benchmark contract: named inputs and measurements with unit, range and meaning.

Controllers, the edge gateway and the field-protocol emulators see only this contract
(BOPTEST-style); the true state is reachable only through :class:`~flocktwin.testbed.house.Oracle`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Signal:
    """A named input or measurement."""

    name: str
    unit: str
    min: float
    max: float
    description: str


@dataclass(frozen=True)
class InterfaceSpec:
    inputs: tuple[Signal, ...]
    measurements: tuple[Signal, ...]

    def input(self, name: str) -> Signal:
        for s in self.inputs:
            if s.name == name:
                return s
        raise KeyError(f"unknown input {name!r}; inputs are {[s.name for s in self.inputs]}")

    def measurement_index(self, name: str) -> int:
        for i, s in enumerate(self.measurements):
            if s.name == name:
                return i
        raise KeyError(f"unknown measurement {name!r}")

    def as_table(self) -> list[dict[str, object]]:
        rows = []
        for kind, sigs in (("input", self.inputs), ("measurement", self.measurements)):
            for s in sigs:
                rows.append(
                    {
                        "kind": kind,
                        "name": s.name,
                        "unit": s.unit,
                        "min": s.min,
                        "max": s.max,
                        "description": s.description,
                    }
                )
        return rows


@dataclass(frozen=True)
class Measurements:
    """Sensor samples over one ``advance`` interval.

    t: sample times, seconds after placement. [s]
    values: array (n_samples, n_measurements); NaN marks a missing sample (dropout).
    """

    names: tuple[str, ...]
    t: np.ndarray
    values: np.ndarray

    def latest(self) -> dict[str, float]:
        if self.values.shape[0] == 0:
            raise ValueError("no samples in this interval")
        row = self.values[-1]
        return {n: float(row[i]) for i, n in enumerate(self.names)}

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.names.index(name)]


@dataclass(frozen=True)
class ClipEvent:
    """An input the plant clipped to its limits."""

    t_s: float
    name: str
    requested: float
    applied: float


def validate_inputs(spec: InterfaceSpec, u: Mapping[str, float]) -> None:
    """Reject unknown names and non-finite values with an error naming the input."""
    names = {s.name for s in spec.inputs}
    for k, val in u.items():
        if k not in names:
            raise KeyError(f"unknown input {k!r}; inputs are {sorted(names)}")
        try:
            f = float(val)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"input {k!r}: {val!r} is not a number") from exc
        if not np.isfinite(f):
            raise ValueError(f"input {k!r}: {val!r} is not finite")
