"""Humidity-adjusted thermal comfort (issue 13): Ross's table and the KPI built on it."""

import numpy as np
import pandas as pd
import pytest

from flocktwin.testbed.kpis import rh_adjusted_tnz_pct
from flocktwin.testbed.physics.birds import humidity_adjusted_target


@pytest.mark.parametrize(
    ("mass_g", "rh", "expected"),
    [
        # grid points of the published table (Aviagen Ross pocket guide, Mitchell/SRUC formula)
        (44, 40, 36.0),
        (44, 70, 29.2),
        (590, 50, 26.8),
        (1530, 60, 20.7),
        # off-grid: linear in RH between 60 and 70 % at day-old weight: (30.8 + 29.2) / 2
        (44, 65, 30.0),
        # edges apply outside the table
        (30, 30, 36.0),
        (3000, 90, 19.3),
    ],
)
def test_humidity_adjusted_target_reads_the_published_table(mass_g, rh, expected):
    # 1e-9: table values and exact midpoints, so only float rounding may differ
    assert humidity_adjusted_target(mass_g, rh) == pytest.approx(expected, abs=1e-9)


def test_the_table_agrees_with_the_ross_age_targets_at_their_humidity():
    # The age targets (30 °C day-old ... 20 °C at 27 d) hold at 60-70 % RH: the table at 65 %
    # and the Ross weights for those ages must land within 1 K of them (the table is a
    # formula fitted by weight, the age targets are rounded to whole degrees).
    from flocktwin.testbed.physics.birds import ROSS_TARGET_C, ROSS_TARGET_DAYS, ross_daily_weight_table

    w = ross_daily_weight_table(70)
    for d, t in zip(ROSS_TARGET_DAYS[:10], ROSS_TARGET_C[:10], strict=True):
        assert abs(humidity_adjusted_target(w[int(d)], 65.0) - t) < 1.0, d


def test_rh_adjusted_tnz_counts_the_share_of_rows_inside_the_adjusted_band():
    # day-old chicks at 40 % RH need 36.0 °C; at 70 % RH 29.2 °C. Margins 2 K below, 3 K above.
    log = pd.DataFrame(
        {
            "body_mass_g": [44.0] * 4,
            "rh_pct": [40.0, 40.0, 70.0, 70.0],
            "t_bird_eff_c": [30.0, 34.5, 30.0, 33.0],  # out (dry, cold), in, in, out (humid, hot)
        }
    )
    assert rh_adjusted_tnz_pct(log, 2.0, 3.0) == pytest.approx(50.0, abs=1e-12)
    assert rh_adjusted_tnz_pct(log.iloc[:0], 2.0, 3.0) == 0.0
    # the unadjusted Ross day-old target 30 °C would call rows 0, 2 and 3 comfortable
    t = log["t_bird_eff_c"].to_numpy()
    assert np.count_nonzero((t >= 28.0) & (t <= 33.0)) == 3
