"""Configuration: defaults, TOML file, environment, flags, and errors naming the field."""

from __future__ import annotations

import pytest

from services.common.config import ConfigError, load_settings


def test_defaults_run_on_one_machine_without_a_file() -> None:
    s = load_settings(environ={})
    assert s.zenoh.connect == ["tcp/127.0.0.1:7447"] and s.router.listen == ["tcp/127.0.0.1:7447"]
    assert s.ingest.stations[0].source == "127.0.0.1"
    assert s.deconflict.t_imminent_s == 2.5 and s.deconflict.t_probable_s == 5.0


def test_file_then_environment_then_flags(tmp_path) -> None:
    path = tmp_path / "dacm.toml"
    path.write_text('[deconflict]\nemergency_distance_m = 20.0\ncycle_hz = 2\n'
                    '[zenoh]\nprefix = "site-a"\n'
                    '[[ingest.stations]]\nid = "zrh"\nsource = "10.1.2.3"\n')
    env = {"DACM_DECONFLICT__CYCLE_HZ": "4", "DACM_ZENOH__CONNECT": '["tcp/10.0.0.9:7447"]'}
    s = load_settings(path, {"deconflict.cycle_hz": 8.0, "zenoh.prefix": None}, environ=env)
    assert s.deconflict.emergency_distance_m == 20.0  # file
    assert s.zenoh.connect == ["tcp/10.0.0.9:7447"]  # environment (JSON)
    assert s.deconflict.cycle_hz == 8.0  # a flag beats the environment
    assert s.zenoh.prefix == "site-a"  # an unset flag changes nothing
    assert [st.id for st in s.ingest.stations] == ["zrh"]


def test_config_file_named_by_environment(tmp_path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[api]\nport = 9999\n")
    assert load_settings(environ={"DACM_CONFIG": str(path)}).api.port == 9999


@pytest.mark.parametrize("tree,field", [
    ({"DACM_DECONFLICT__CYCLE_HZ": "-1"}, "deconflict.cycle_hz"),
    ({"DACM_API__PORT": "70000"}, "api.port"),
    ({"DACM_DECONFLICT__NO_SUCH": "1"}, "deconflict.no_such"),
])
def test_invalid_values_name_the_field(tree: dict, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_settings(environ=tree)
    assert field in str(err.value)


def test_missing_and_broken_files_are_clear(tmp_path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_settings(tmp_path / "nope.toml", environ={})
    bad = tmp_path / "bad.toml"
    bad.write_text("[deconflict\n")
    with pytest.raises(ConfigError, match="bad.toml"):
        load_settings(bad, environ={})


def test_the_example_file_lists_the_defaults() -> None:
    from pathlib import Path

    from services.common.config import Settings

    example = Path(__file__).resolve().parents[1] / "deploy" / "dacm.example.toml"
    assert load_settings(example, environ={}) == Settings()


def test_the_flight_planning_interface_needs_its_audience_and_issuer(tmp_path) -> None:
    """With no audience configured any audience was accepted, and the issuer was not checked."""
    for env, missing in (({"DACM_API__FP_PUBLIC_KEY": "k.pem"}, "fp_audience"),
                         ({"DACM_API__FP_PUBLIC_KEY": "k.pem", "DACM_API__FP_AUDIENCE": "h"}, "fp_issuer")):
        with pytest.raises(ConfigError, match=missing):
            load_settings(None, environ=env)
