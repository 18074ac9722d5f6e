"""Configuration loading: presets, strict keys, field-naming errors."""

import pytest

from flocktwin.config import ConfigError, load_config, load_preset, preset_names


def test_presets_load():
    assert {"default", "paper"} <= set(preset_names())
    d = load_preset("default")
    assert d.geometry.length_m == 120 and d.geometry.width_m == 15
    assert d.flock.birds_placed == 25_000
    assert 300 <= d.equipment.heaters.capacity_kw <= 700  # hundreds of kW, sized for winter
    # 11 x 54-in fans at ~10.4 m3/s (25 Pa) through 42 m2: 2.5-3 m/s design tunnel speed
    tu = d.equipment.tunnel_fans
    v = tu.count * tu.free_air_flow_m3_s * (1 - 25 / tu.shutoff_pressure_pa) / d.geometry.tunnel_cross_section_m2
    assert 2.5 <= v <= 3.0


def test_paper_preset_keeps_reference_bounds():
    p = load_preset("paper")
    assert p.equipment.heaters.capacity_kw == 50.0
    assert p.welfare.tnz_mode == "fixed" and p.welfare.fixed_band_c == (18.0, 25.0)


def test_unknown_key_is_named(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text('base = "default"\n[geometry]\nlenght_m = 100\n')
    with pytest.raises(ConfigError, match=r"geometry\.lenght_m: unknown key"):
        load_config(f)


def test_bad_value_names_field_and_reason(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text(
        "[equipment.tunnel_fans]\ncount = 11\nfree_air_flow_m3_s = -3\nshutoff_pressure_pa = 100\npower_kw = 1\n"
    )
    with pytest.raises(
        ConfigError, match=r"equipment\.tunnel_fans\.free_air_flow_m3_s: Input should be greater than 0"
    ):
        load_config(f)


def test_not_toml_and_missing_file(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text("[[[nope")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(f)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="unknown preset"):
        load_preset("nosuch")


def test_sensor_outside_house_rejected():
    with pytest.raises(ConfigError, match="outside the house"):
        load_preset("default", {"sensors": {"gas_positions_m": [150.0]}})


def test_user_file_with_base_overrides(tmp_path):
    f = tmp_path / "x.toml"
    f.write_text('base = "paper"\nname = "mine"\n[scenario]\nstart = 2021-07-01\ndays = 3\n')
    c = load_config(f)
    assert c.name == "mine" and c.scenario.days == 3 and c.equipment.heaters.capacity_kw == 50.0
