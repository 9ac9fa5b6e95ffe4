"""Scenario schema: defaults, shipped scenarios, ranges, and errors that name their field."""

import pytest

from mtp_sumo.config import (DEFAULT_PROFILES, ConfigError, Controller, DriverRegime, Scenario, load_scenario,
                             parse_scenario)


def test_empty_mapping_gives_the_defaults():
    """An empty scenario is valid and carries the documented defaults."""
    s = parse_scenario({})
    assert s == Scenario()
    assert s.simulation.step_s == 0.1 and s.simulation.time_limit_s == 30.0 and s.simulation.seed == 0
    assert s.trials == 20 and s.agents == ()
    assert s.network.net_file is None and s.network.junction == "C"
    assert s.drivers.regime is DriverRegime.decentralized
    assert (s.ego.arm, s.ego.destination, s.ego.controller) == ("south", "north", Controller.mpc)
    assert s.ego.start_distance_m == (50.0, 50.0) and s.ego.takeover_radius_m == 25.0
    assert s.profile("normal") == DEFAULT_PROFILES["normal"]


def test_every_shipped_scenario_loads(repo_root):
    """Each scenarios/*.yaml loads with load_scenario, network and junction checks included."""
    paths = sorted((repo_root / "scenarios").glob("*.yaml"))
    assert len(paths) >= 6
    for path in paths:
        scenario = load_scenario(path)
        assert scenario.name == path.stem
        assert 1 <= len(scenario.agents) <= 3


@pytest.mark.parametrize("value, expected", [
    (50, (50.0, 50.0)),
    (42.5, (42.5, 42.5)),
    ([45, 55], (45.0, 55.0)),
    ([40.0, 40.0], (40.0, 40.0)),
])
def test_ranges_parse(value, expected):
    """A range field takes one number (-> (x, x)) or [low, high] (-> (low, high))."""
    s = parse_scenario({"ego": {"start_distance_m": value},
                        "profiles": {"p": {"target_speed_kmh": value}}})
    assert s.ego.start_distance_m == expected
    assert s.profiles["p"].target_speed_kmh == expected


def test_profiles_merge_over_defaults():
    """A scenario profile adds to (or overrides) the built-in cautious/normal/aggressive ones."""
    s = parse_scenario({"profiles": {"normal": {"target_speed_kmh": 33}, "slow": {"target_speed_kmh": 5}},
                        "ego": {"profile": "slow"}, "agents": [{"arm": "west", "destination": "east",
                                                                "profile": ["normal", "cautious"]}]})
    assert s.profile("normal").target_speed_kmh == (33.0, 33.0)
    assert s.profile("cautious") == DEFAULT_PROFILES["cautious"]
    assert s.agents[0].profile == ("normal", "cautious")


@pytest.mark.parametrize("data, field, words", [
    ({"ego": {"speeed": 3}}, "ego.speeed", "unknown key"),
    ({"simulation": {"step_s": "fast"}}, "simulation.step_s", "number"),
    ({"simulation": {"time_limit_s": -1}}, "simulation.time_limit_s", "greater than"),
    ({"trials": 0}, "trials", "greater than or equal to 1"),
    ({"agents": [{"arm": "west", "destination": "west"}]}, "agents.0.destination", "origin"),
    ({"agents": [{"arm": "west"}]}, "agents.0.destination", "missing"),
    ({"agents": [{"arm": "west", "destination": "east", "profile": "sleepy"}]}, "agents.0.profile", "sleepy"),
    ({"ego": {"start_distance_m": [60, 40]}}, "ego.start_distance_m", "above high"),
    ({"ego": {"start_distance_m": [1, 2, 3]}}, "ego.start_distance_m", "[low, high]"),
    ({"ego": {"arm": "up"}}, "ego.arm", "unknown arm"),
    ({"ego": {"mtpnav": {"latent_temperature": 0}}}, "ego.mtpnav.latent_temperature", "greater than 0"),
    ({"agents": [{"arm": "south", "destination": "east"}]}, "agents.0.arm", "already used by ego"),
    ({"profiles": {"p": {"target_speed_kmh": 30, "car_following_model": "Wiedemann"}}},
     "profiles.p.car_following_model", "EIDM"),
    ({"profiles": {"p": {"target_speed_kmh": 30, "reaction_time_s": -0.5}}}, "profiles.p.reaction_time_s",
     "below the minimum"),
    ({"profiles": {"p": {"target_speed_kmh": 30, "car_following_model": "IDM",
                         "car_following_params": {"treaction": 0.5}}}},
     "profiles.p.car_following_params.treaction", "not a parameter of SUMO's IDM"),
    ({"profiles": {"p": {"target_speed_kmh": 30, "full_stop_prob": 1.5}}}, "profiles.p.full_stop_prob",
     "less than or equal to 1"),
    ({"profiles": {"p": {"target_speed_kmh": 30, "startup_delay_s": -1}}}, "profiles.p.startup_delay_s",
     "greater than or equal to 0"),
    ({"profiles": {"bad name": {"target_speed_kmh": 30}}}, "profiles", "letters, digits"),
    ({"agents": [{"arm": a, "destination": "south" if a != "south" else "north"}
                 for a in ("west", "north", "east", "south")]}, "agents", "arms"),
])
def test_bad_values_raise_config_error_naming_the_field(data, field, words):
    """Each bad scenario raises ConfigError whose field is the dotted path and whose message says why."""
    with pytest.raises(ConfigError) as info:
        parse_scenario(data)
    assert info.value.field == field
    assert words in str(info.value)
    assert str(info.value).startswith(field + ": ")


@pytest.mark.parametrize("data, field", [
    ({"trials": True}, "trials"),
    ({"simulation": {"step_s": True}}, "simulation.step_s"),
])
def test_booleans_are_not_numbers(data, field):
    """YAML yes/true is rejected for numeric fields, as it already is for range fields."""
    with pytest.raises(ConfigError) as info:
        parse_scenario(data)
    assert info.value.field == field


def test_range_rejects_boolean():
    """A boolean is not a range value."""
    with pytest.raises(ConfigError) as info:
        parse_scenario({"ego": {"start_distance_m": True}})
    assert info.value.field == "ego.start_distance_m"


def test_relative_net_file_resolves_against_scenario_dir(tmp_path):
    """A relative network.net_file is resolved against base_dir (the scenario file's folder)."""
    s = parse_scenario({"network": {"net_file": "nets/x.net.xml"}}, base_dir=tmp_path)
    assert s.network.net_file == (tmp_path / "nets" / "x.net.xml").resolve()
