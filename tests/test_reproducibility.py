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
from flocktwin.study.consistency import rbc_ekf_blocks

for _, house, ekf, _ in rbc_ekf_blocks(load_preset("default"), days=1.0, seed=1):
    pass
z = house.oracle().zone_state()
kpi = house.oracle().accumulators()[0]
print(ekf.x.tobytes().hex(), ekf.P.tobytes().hex(), z.t_air_c.to_numpy().tobytes().hex(), kpi.tobytes().hex())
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


_MPC_SCRIPT = """
import sys
import numpy as np
from flocktwin.config import load_preset
from flocktwin.control import load_controller
from flocktwin.study.closed_loop import run_closed_loop

if sys.argv[1] == "twin-first":
    # compile the twin's shared helpers from Python before any jitted caller needs them
    from flocktwin.twin import layout as T
    from flocktwin.twin.model import f, jacobians
    x = np.full(T.NX, 1.0); u = np.full(T.NU, 0.5); w = np.full(T.NW, 1.0); p = np.full(T.NP, 1.0)
    f(0.0, x, u, w, p); jacobians(0.0, x, u, w, p)
cfg = load_preset("default", {"scenario": {"days": 1.0, "start": "2021-01-10", "seed": 3}})
ctl = load_controller("mpc")
res = run_closed_loop(cfg, ctl, seed=3, planner=True)
import flocktwin
print(flocktwin.__file__)
print(ctl.ekf.x.tobytes().hex(), " ".join(float(v).hex() for v in res.kpis.values()))
"""


@pytest.mark.slow
def test_an_mpc_cycle_is_bit_identical_across_install_locations_and_compile_orders(tmp_path):
    """The same MPC day from two copies of the package at different paths, each on an empty
    numba cache, one compiling the twin's helpers from Python first: bit-identical EKF state
    and KPIs. numba compiles a function without explicit fastmath flags with the flags of
    its first jitted caller and caches that compile under its signature alone, so before
    every function declared its own flags (flocktwin._jit.njit) the first caller decided
    how the twin's f_into was compiled, and cycles differed between installs."""
    import shutil
    from pathlib import Path

    import flocktwin

    src = Path(flocktwin.__file__).resolve().parent
    runs = []
    # the two installs run side by side (each compiles cold, on its own cache): the result
    # cannot depend on it, and the suite's time halves on two cores
    for k, (where, order) in enumerate((("a", "mpc-first"), ("a-much-longer-install-path", "twin-first"))):
        root = tmp_path / where / "site"
        shutil.copytree(src, root / "flocktwin", ignore=shutil.ignore_patterns("__pycache__"))
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / f"numba{k}"), "PYTHONPATH": str(root)}
        p = subprocess.Popen(
            [sys.executable, "-c", _MPC_SCRIPT, order],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=tmp_path,
        )
        runs.append((root, p))
    outs = []
    for root, p in runs:
        stdout, stderr = p.communicate()
        assert p.returncode == 0, stderr[-3000:]
        path, result = stdout.strip().splitlines()[-2:]
        assert path.startswith(str(root)), path  # the copy ran, not the installed package
        outs.append(result)
    assert outs[0] == outs[1]


def test_the_project_decorator_refuses_contract_and_sets_flags():
    from flocktwin._jit import njit

    with pytest.raises(ValueError, match="contract"):
        njit(fastmath={"reassoc", "contract"})
    with pytest.raises(ValueError, match="contract"):
        njit(fastmath=True)
    f = njit(cache=False)(lambda x: x + 1.0)
    assert f(1.0) == 2.0 and f.targetoptions["fastmath"] is False
