"""kerb.toml parsing: a good config loads; every bad key is named in the error."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.errors import KerbError
from pipeline.nightly.config import load_config
from tests.nightly_fixtures import GOOD, write_config

REPO = Path(__file__).resolve().parents[1]


def test_good_config_resolves_paths_relative_to_the_file(tmp_path):
    cfg = load_config(write_config(tmp_path, GOOD))
    assert cfg.osm == tmp_path / "city.osm"
    assert cfg.vehicles[0].folders == (tmp_path / "inbox" / "car1",)
    assert cfg.vehicles[0].dbc == tmp_path / "car.dbc"
    assert cfg.problems == ("expected", "robust")
    assert cfg.budget_kwh == 2.0 and cfg.validate_trips == 0
    assert cfg.export_dir == tmp_path / "out"
    (tmp_path / "inbox" / "car1" / "b.csv").write_text("x")
    (tmp_path / "inbox" / "car1" / "a.csv").write_text("x")
    (tmp_path / "inbox" / "car1" / "c.log").write_text("x")
    assert [p.name for p in cfg.vehicles[0].files("gps")] == ["a.csv", "b.csv"]
    assert [p.name for p in cfg.vehicles[0].files("can")] == ["c.log"]


def test_example_config_is_valid_toml_with_every_section():
    import tomllib

    raw = tomllib.loads((REPO / "kerb.example.toml").read_text())
    assert {"network", "vehicles", "density", "plan", "validate", "export"} <= set(raw)


@pytest.mark.parametrize("edit, key", [
    (lambda s: s.replace('osm = "city.osm"', 'osm = "nope.osm"'), "network.osm"),
    (lambda s: s.replace('osm = "city.osm"', 'osm = 3'), "network.osm"),
    (lambda s: s.replace('id = "car1"\n', ''), "vehicles[0].id"),
    (lambda s: s.replace('inbox = "inbox/car1"', 'inbox = "missing"'), "vehicles[0].inbox[0]"),
    (lambda s: s.replace('dbc = "car.dbc"\n', ''), "vehicles[0].dbc"),
    (lambda s: s.replace('problems = ["expected", "robust"]', 'problems = ["cheapest"]'), "plan.problems[0]"),
    (lambda s: s.replace('budget_kwh = 2', 'budget_kwh = -1'), "plan.budget_kwh"),
    (lambda s: s.replace('budget_kwh = 2', 'budget_kwh = "2"'), "plan.budget_kwh"),
    (lambda s: s.replace('trips = 0', 'trips = -3'), "validate.trips"),
    (lambda s: s.replace('trips = 0', 'trips = true'), "validate.trips"),
    (lambda s: s.replace('[export]', '[export]\nfolde = "x"'), "export.folde"),
    (lambda s: s + '\n[[vehicles]]\nid = "car1"\ninbox = "inbox/car1"\ngps = ["*.csv"]\n', "vehicles"),
    (lambda s: s.replace('[network]\nosm = "city.osm"', '[network]\nosm = "city.osm"\nmax_segment_m = 0'),
     "network.max_segment_m"),
])
def test_bad_keys_are_named(tmp_path, edit, key):
    with pytest.raises(KerbError) as e:
        load_config(write_config(tmp_path, edit(GOOD)))
    assert f": {key}" in str(e.value), str(e.value)


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(KerbError, match="config file not found"):
        load_config(tmp_path / "none.toml")
    with pytest.raises(KerbError, match="not valid TOML"):
        load_config(write_config(tmp_path, "[network\nosm="))
    with pytest.raises(KerbError, match="vehicles: missing"):
        load_config(write_config(tmp_path, '[network]\nosm = "city.osm"\n'))
