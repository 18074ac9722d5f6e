"""EKF consistency on the testbed: the Monte Carlo NIS/NEES test (Bar-Shalom et al. 2001,
sec. 5.4) on seeds held out from the tuning (1-3)."""

import pytest

from flocktwin.config import load_preset
from flocktwin.study.consistency import run_consistency


@pytest.mark.slow
def test_ekf_consistent_on_held_out_seeds():
    res = run_consistency(load_preset("default"), days=3.0, seeds=(4, 5, 6))
    # a consistent filter keeps the 3-run mean inside the chi2(3)/3 95 % band at 95 % of
    # the time points; 90 % allows for the finite, time-correlated sample
    for g in ("t_air", "w", "co2", "nh3"):
        assert res["nees_share_in_band"][g] >= 0.90, (g, res["nees_share_in_band"])
    # RH failed this (89 % on seeds 4-8) until the twin got its moisture source state:
    # litter evaporation, 17 of 28 g/s with day-old chicks, was missing from the model
    for g in ("t", "rh", "co2", "nh3"):
        assert res["nis_share_in_band"][g] >= 0.90, (g, res["nis_share_in_band"])
