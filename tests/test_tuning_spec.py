"""The one schema of a tuning spec: TuneSpec.to_dict / from_dict, used by TOML and result.json."""

import json

import pytest

from quadtune.model import InputError, Payload
from quadtune.tuning.spec import Scenario, TuneSpec

from conftest import ROOT


def _json_round_trip(spec):
    return TuneSpec.from_dict(json.loads(json.dumps(spec.to_dict())))


def test_round_trip_with_payloads_and_ranges():
    spec = TuneSpec(scenarios=(Scenario("heavy", Payload(0.25, (0.01, 0.0, 0.04), (0.05, 0.05, 0.02)),
                                        inertia_scale=1.2, thrust_scale=0.9),
                               Scenario("light")),
                    payload_range_kg=(0.0, 0.2, 3), settling_time_s=0.8, variables=("rate_p", "rate_d"),
                    step_deg={"roll": 8.0, "pitch": 8.0, "yaw": 4.0}, reference="doublets")
    back = _json_round_trip(spec)
    assert back == spec
    assert back.scenarios[0].payload == spec.scenarios[0].payload
    assert [s.name for s in back.all_scenarios()] == [s.name for s in spec.all_scenarios()]


def test_defaults_round_trip_and_keep_result_json_keys():
    d = TuneSpec().to_dict()
    assert TuneSpec.from_dict(d) == TuneSpec()
    assert set(d) == set(TuneSpec.__dataclass_fields__)
    with_payload = TuneSpec().with_payload(Payload(0.1, (0.0, 0.0, 0.05)))
    sc = with_payload.to_dict()["scenarios"][0]
    assert sc == {"name": "payload +100 g", "inertia_scale": 1.0, "thrust_scale": 1.0,
                  "payload": {"mass": 0.1, "offset": [0.0, 0.0, 0.05], "size": [0.0, 0.0, 0.0]}}
    assert _json_round_trip(with_payload) == with_payload


def test_toml_file_reads_through_the_same_schema():
    spec = TuneSpec.from_toml(ROOT / "datasets" / "tune_spec.toml")
    assert spec.scenarios[0] == Scenario("payload +100 g", Payload(0.1, (0.0, 0.0, 0.05)))
    assert _json_round_trip(spec) == spec
    # the flat TOML spelling and the nested one give the same scenario
    flat = Scenario.from_dict({"name": "x", "payload_mass_kg": 0.1, "payload_offset_m": [0, 0, 0.05]})
    assert flat == Scenario.from_dict(Scenario("x", Payload(0.1, (0, 0, 0.05))).to_dict())


def test_bad_settings_name_the_field(tmp_path):
    with pytest.raises(InputError, match="unknown setting") as err:
        TuneSpec.from_dict({"overshoot": 0.1})
    assert err.value.field == "overshoot"
    with pytest.raises(InputError) as err:
        TuneSpec.from_dict({"scenarios": [{"name": "x", "mass": 1.0}]})
    assert err.value.field == "scenarios"
    bad = tmp_path / "s.toml"
    bad.write_text('[[scenarios]]\nname = "x"\ninertia_scale = "big"\n')
    with pytest.raises(InputError, match="finite number") as err:
        TuneSpec.from_toml(bad)
    assert err.value.path == str(bad) and err.value.field == "scenarios.inertia_scale"
