from __future__ import annotations

import math
from pathlib import Path

import pytest

from hil.core.errors import ConfigError, HilError
from hil.plant.params import HydraulicParams


def test_default_set_matches_plant_parameters_md() -> None:
    p = HydraulicParams.default()
    assert p.mean_area == pytest.approx(9.488e-4, rel=1e-4)
    assert p.supply_pressure == 1.0e7
    assert p.mass == pytest.approx(p.mean_area * p.supply_pressure / 5384, rel=1e-3)
    assert p.hydraulic_stiffness == pytest.approx(4 * 1.2e9 / 1.128e-3)


def test_round_trip_through_toml_dict() -> None:
    p = HydraulicParams.default()
    assert HydraulicParams.from_toml_dict(p.to_toml_dict()) == p


def _write(tmp_path: Path, data: dict) -> Path:
    lines = []
    for section, table in data.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {v!r}" for k, v in table.items()]
    path = tmp_path / "p.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_missing_key_is_named(tmp_path: Path) -> None:
    data = HydraulicParams.default().to_toml_dict()
    del data["valve"]["overlap"]
    with pytest.raises(ConfigError, match=r"valve\.overlap"):
        HydraulicParams.load(_write(tmp_path, data))


@pytest.mark.parametrize(
    ("section", "key", "value", "why"),
    [
        ("cylinder", "moving_mass_kg", -1.0, "> 0"),
        ("cylinder", "rod_diameter_m", 0.05, "smaller than"),
        ("valve", "overlap", 1.2, r"\(0, 1\)"),
        ("friction", "static_n", 50.0, ">="),
        ("sensor", "noise_std_m", -1e-6, ">= 0"),
        ("supply", "pressure_pa", math.inf, "finite"),
    ],
)
def test_non_physical_value_is_named(tmp_path: Path, section: str, key: str, value: float,
                                     why: str) -> None:
    data = HydraulicParams.default().to_toml_dict()
    data[section][key] = value
    with pytest.raises(ConfigError, match=rf"{section}\.{key}.*{why}"):
        HydraulicParams.load(_write(tmp_path, data))


def test_unknown_key_and_bad_toml(tmp_path: Path) -> None:
    data = HydraulicParams.default().to_toml_dict()
    data["valve"]["overlapp"] = 0.3
    with pytest.raises(ConfigError, match="overlapp"):
        HydraulicParams.load(_write(tmp_path, data))
    bad = tmp_path / "bad.toml"
    bad.write_text("[valve\n")
    with pytest.raises(HilError, match="not valid TOML"):
        HydraulicParams.load(bad)
    with pytest.raises(ValueError, match="cannot read"):
        HydraulicParams.load(tmp_path / "absent.toml")
