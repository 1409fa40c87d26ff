"""Scenario TOML validation (issue: scenarios; DESIGN.md scenario keys)."""

import pytest

from rvc.config import ScenarioError, load_scenario, scenario_from_dict


def test_default_scenario_has_the_design_keys():
    s = load_scenario()
    assert s.seed == 1
    assert s.eye.vein_diameter_um == (80.0, 120.0)
    assert s.microscope.px_per_mm == pytest.approx(136.33)
    assert s.microscope.tilt_deg == 3.0 and s.microscope.rotation_deg == 0.0
    assert s.motion.breathing_amplitude_um == 0.0 and s.motion.breathing_hz == 0.2
    assert s.faults == ()


def test_full_design_example_parses(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(
        'seed = 7\n[eye]\nvein_diameter_um = [80, 120]\n[microscope]\npx_per_mm = 136.33\ntilt_deg = 3.0\n'
        'rotation_deg = 10.0\n[motion]\nbreathing_amplitude_um = 50.0\nbreathing_hz = 0.25\n'
        '[[faults]]\nkind = "camera_freeze"\nat_s = 10.0\nduration_s = 0.5\n'
    )
    s = load_scenario(f)
    assert s.seed == 7 and s.microscope.rotation_deg == 10.0
    assert s.faults[0].kind == "camera_freeze" and s.faults[0].duration_s == 0.5


@pytest.mark.parametrize(
    "data, words",
    [
        ({"bogus": 1}, ["unknown key 'bogus'"]),
        ({"eye": {"vein_diameter": [1, 2]}}, ["unknown key 'eye.vein_diameter'", "vein_diameter_um"]),
        ({"microscope": {"tilt_deg": "three"}}, ["microscope.tilt_deg", "expected a number"]),
        ({"microscope": {"tilt_deg": 45.0}}, ["microscope.tilt_deg", "out of range", "[0.0, 15.0]"]),
        ({"microscope": {"px_per_mm": float("nan")}}, ["microscope.px_per_mm"]),
        ({"eye": {"vein_diameter_um": [120, 80]}}, ["eye.vein_diameter_um", "above high"]),
        ({"eye": {"vein_diameter_um": 100}}, ["eye.vein_diameter_um", "[low, high]"]),
        ({"seed": 1.5}, ["seed", "integer"]),
        ({"seed": True}, ["seed"]),
        ({"eye": 3}, ["eye", "expected a table"]),
        ({"faults": [{"kind": "meteor"}]}, ["faults[0].kind", "meteor"]),
        ({"faults": {"kind": "camera_freeze"}}, ["faults", "array of tables"]),
        ({"faults": [{"kind": "camera_freeze", "at_s": -1}]}, ["faults[0].at_s", "out of range"]),
    ],
)
def test_bad_values_name_the_key(data, words):
    with pytest.raises(ScenarioError) as e:
        scenario_from_dict(data)
    for w in words:
        assert w in str(e.value)


def test_bad_files(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")
    f = tmp_path / "broken.toml"
    f.write_text("seed = = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(f)
    f.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ScenarioError, match="UTF-8"):
        load_scenario(f)
