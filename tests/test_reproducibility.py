"""Results must not depend on the state of numba's on-disk cache.

numba fused multiply-adds differently in a fresh compile and in code loaded from its
cache when "contract" was among the fastmath flags: the EKF states of a one-day run
differed by 3e-15, and the closed loop amplified that into different cycle KPIs (MPC
winter TNZ 95.88 % on an empty cache, 96.19 % rerun on the cache it had filled). The
reference here is the same computation run twice: once compiling everything, once
loading everything from the cache the first run wrote; the states must agree bit for bit.
"""

import os
import subprocess
import sys

import pytest

_SCRIPT = """
from flocktwin.config import load_preset
from flocktwin.control import controller_context, load_controller
from flocktwin.testbed.house import make_house
from flocktwin.testbed.weather import GHI
from flocktwin.twin.observe import Observer, start_ekf
from flocktwin.twin.params import nominal_params

cfg = load_preset("default")
house = make_house(cfg, 1)
ctl = load_controller("rbc")
ctl.reset(controller_context(house))
names = [s.name for s in house.spec.measurements]
p = nominal_params(cfg, house.weather.annual_mean_c, house.weather.pressure_pa)
obs = Observer.for_config(cfg, names, house.weather.pressure_pa)
y = house.advance({}, 1.0)
ekf = None
for _ in range(288):
    u = ctl.step(house.t, y.latest())
    y = house.advance(u, 300.0)
    U, W, Y = obs.arrays(names, y.values, house.weather.at(y.t, GHI))
    if ekf is None:
        ekf = start_ekf(obs, Y, W, p, cfg.flock.birds_placed)
    ekf.run(U, W, Y)
z = house.oracle().zone_state()
print(ekf.x.tobytes().hex(), ekf.P.tobytes().hex(), z.t_air_c.to_numpy().tobytes().hex(), house.kpi.tobytes().hex())
"""


@pytest.mark.slow
def test_results_do_not_depend_on_the_numba_cache(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}

    def run() -> str:
        out = subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr[-2000:]
        return out.stdout.strip()

    cold = run()  # compiles everything and fills the cache
    assert any((tmp_path / "numba").rglob("*.nbi")), "the first run should have written numba's cache"
    warm = run()  # loads everything from it
    # bitwise: any difference, however small, grows into different closed-loop KPIs
    assert cold == warm
