"""curve_aq's frozen setting (study/tune.choose) on synthetic grids."""

from flocktwin.study.tune import choose


def _g(co2, nh3, match, hours, tnz, cost):
    return {
        "co2_threshold_ppm": co2,
        "nh3_threshold_ppm": nh3,
        "matches_mpc": match,
        "nh3_hours_over_20ppm": hours,
        "time_in_tnz_pct": tnz,
        "energy_cost_usd": cost,
    }


def test_the_cheapest_matching_point_wins():
    grid = [_g(2000, 8, True, 10, 97, 300), _g(2500, 11, True, 11, 96.5, 200), _g(2750, 17, False, 90, 95, 100)]
    c, rule = choose(grid)
    assert rule == "match" and c["energy_cost_usd"] == 200


def test_without_a_match_welfare_comes_before_cost():
    grid = [
        _g(2000, 8, False, 133.3, 80.6, 26_678),
        _g(2750, 14, False, 135.2, 94.0, 19_770),  # within 2 h of the fewest NH3 hours, best TNZ
        _g(2750, 17, False, 235.3, 95.1, 17_919),  # better TNZ and cheaper, but 100 h more NH3
    ]
    c, rule = choose(grid, margin_h=2.0)
    assert rule == "closest_welfare" and (c["co2_threshold_ppm"], c["nh3_threshold_ppm"]) == (2750, 14)
