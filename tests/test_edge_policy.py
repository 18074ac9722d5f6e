"""Cloud overrides are checked against equipment and welfare limits; offloading decisions."""

import math

import pytest

from conftest import house_with
from flocktwin.config import load_preset
from flocktwin.edge.policy import (
    LinkState,
    Offload,
    check_override,
    offload_decision,
    rejection_event,
    welfare_band,
)
from flocktwin.edge.protocol import SetpointPlan, decode, encode


@pytest.fixture
def ctx():
    cfg = load_preset("default")
    return house_with(cfg).spec, cfg.welfare


def _plan(**sp):
    return SetpointPlan(farm="farm-a", plan_id="p1", t_start=0.0, step_s=300.0, setpoints=sp, override=True)


def test_valid_override_accepted(ctx):
    spec, welfare = ctx
    d = check_override(_plan(heater=[100.0, 200.0], t_air_setpoint_c=[30.0]), spec, welfare, 1.0, "farm-a")
    assert d.accepted


@pytest.mark.parametrize(
    ("sp", "words"),
    [
        ({"heater": [900.0]}, "heater[0] = 900 lies outside the equipment range 0..436"),
        ({"fan_tunnel": [-1.0]}, "fan_tunnel[0] = -1 lies outside"),
        ({"inlet": [math.nan]}, "not finite"),
        ({"warp_drive": [1.0]}, "unknown setpoint 'warp_drive'"),
        ({"t_air_setpoint_c": [20.0]}, "outside the welfare band 28..32"),  # day-old chicks at 20 °C
    ],
)
def test_override_outside_limits_refused_with_reason(ctx, sp, words):
    spec, welfare = ctx
    d = check_override(_plan(**sp), spec, welfare, 0.0, "farm-a")
    assert not d.accepted and words in d.reason
    ev = decode(encode(rejection_event(d, _plan(**sp), seq=0, t=0.0)))
    assert ev.code == "OVERRIDE_REJECTED" and words in ev.detail["reason"]


def test_override_for_another_farm_refused(ctx):
    spec, welfare = ctx
    assert not check_override(_plan(heater=[1.0]), spec, welfare, 1.0, "farm-b").accepted


def test_paper_preset_uses_fixed_band():
    assert welfare_band(load_preset("paper").welfare, 0.0) == (18.0, 25.0)


def test_offloading_rules():
    good = LinkState(up=True, bandwidth_bps=2e6, loss=0.1)
    down = LinkState(up=False, bandwidth_bps=0.0, loss=1.0)
    assert offload_decision(0, 10_000_000, down, 0.0, False) is Offload.NOW  # welfare always
    assert offload_decision(5, 1_000, down, 1e9, False) is Offload.LATER
    assert offload_decision(5, 1_000, good, 1e9, False) is Offload.NOW
    assert offload_decision(5, 1_000, good, 10.0, False) is Offload.LATER  # over budget
    clip = 2_500_000  # 10-s anomaly clip: 11 s of airtime
    assert offload_decision(7, clip, good, 1e9, False) is Offload.LATER
    assert offload_decision(7, clip, good, 1e9, True) is Offload.NOW  # off-peak window
    assert offload_decision(9, 60_000_000, good, 1e12, True) is Offload.NEVER
