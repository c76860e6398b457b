"""dynslam.config loader: unknown keys name the closest key, types and ranges are checked,
--set strings parse, and the resolved config survives dump -> load unchanged."""

from __future__ import annotations

import dataclasses

import pytest

from dynslam.config import (
    DynSlamConfig,
    all_keys,
    config_from_yaml,
    config_to_dict,
    dump_config,
    load_config,
    parse_override,
)
from dynslam.errors import ConfigError


def write(tmp_path, text: str, name: str = "cfg.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_defaults_and_overrides_in_order(tmp_path):
    path = write(tmp_path, "input:\n  max_difference: 0.03\nkeyframes:\n  max_frames: 10\n")
    cfg = load_config(path, ["keyframes.max_frames=20", "loops.enabled=false"])
    assert cfg.input.max_difference == 0.03
    assert cfg.keyframes.max_frames == 20  # --set wins over the file
    assert cfg.loops.enabled is False
    assert cfg.input.camera == DynSlamConfig().input.camera  # untouched keys keep defaults


def test_load_does_not_modify_the_base_config():
    base = DynSlamConfig()
    cfg = load_config(None, ["keyframes.max_frames=7"], base=base)
    assert cfg.keyframes.max_frames == 7
    assert base.keyframes.max_frames == DynSlamConfig().keyframes.max_frames


@pytest.mark.parametrize("text, expected", [
    ("inptu:\n  camera: auto\n", "did you mean 'input'"),
    ("input:\n  camra: auto\n", "did you mean 'input.camera'"),
    ("odometry:\n  camera: auto\n", "did you mean 'input.camera'"),  # right key, wrong section
    ("keyframes:\n  max_frame: 3\n", "did you mean 'keyframes.max_frames'"),
])
def test_unknown_keys_name_the_dotted_path_and_the_closest_key(tmp_path, text, expected):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert expected in str(err.value)
    assert str(err.value).startswith(path)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("override, expected", [
    ("odometry.metod=dvo", "did you mean 'odometry.method'"),
    ("camera=auto", "did you mean 'input.camera'"),
    ("ODOMETRY.LEVELS=3", "did you mean 'odometry.levels'"),  # keys are lower case: the suggestion ignores case
    ("Masking.Mode=motion", "did you mean 'masking.mode'"),
    ("masking.mode=Motion", "did you mean 'motion'"),
    ("input.camera.x=1", "SECTION.KEY=VALUE"),
    ("input.camera", "expected KEY=VALUE"),
    ("=3", "SECTION.KEY=VALUE"),
])
def test_bad_set_strings(override, expected):
    with pytest.raises(ConfigError) as err:
        load_config(None, [override])
    assert expected in str(err.value)


@pytest.mark.parametrize("override, expected", [
    ("run.threads=0", "below the minimum 1"),
    ("detection.score_threshold=1.5", "above the maximum 1"),
    ("run.threads=1.5", "expected int"),
    ("run.threads=two", "expected int"),
    ("run.threads=true", "expected int"),
    ("input.max_difference=abc", "expected float"),
    ("input.max_difference=.nan", "expected float (finite)"),
    ("input.max_difference=.inf", "expected float (finite)"),
    ("input.max_difference=[1, 2]", "expected float"),
    ("loops.enabled=maybe", "expected bool"),
    ("loops.enabled=2", "expected bool"),
    ("input.camera=freiburg4", "did you mean 'freiburg3'"),
    ("input.camera=[a]", "expected str"),
    ("input.camera={a: 1}", "expected str"),
    ("detection.dynamic_classes={a: 1}", "expected list"),
    ("detection.dynamic_classes=[[a]]", "expected list"),
])
def test_types_and_ranges_are_checked(override, expected):
    with pytest.raises(ConfigError) as err:
        load_config(None, [override])
    assert expected in str(err.value)
    assert override.split("=")[0] in str(err.value)


def test_cross_key_check():
    with pytest.raises(ConfigError, match="min_depth must be below max_depth"):
        load_config(None, ["input.min_depth=5", "input.max_depth=4"])


@pytest.mark.parametrize("override, key, value", [
    ("input.max_difference=0.05", ("input", "max_difference"), 0.05),
    ("input.max_difference=1e-2", ("input", "max_difference"), 0.01),  # PyYAML reads 1e-2 as text
    ("input.max_difference=1", ("input", "max_difference"), 1.0),
    ("run.threads=3", ("run", "threads"), 3),
    ("run.threads=4.0", ("run", "threads"), 4),
    ("loops.enabled=off", ("loops", "enabled"), False),
    ("loops.enabled=True", ("loops", "enabled"), True),
    ("detection.dynamic_classes=[person, dog]", ("detection", "dynamic_classes"), ["person", "dog"]),
    ("detection.dynamic_classes=person,cat", ("detection", "dynamic_classes"), ["person", "cat"]),
    ("detection.model=", ("detection", "model"), ""),
    ("detection.model=models/a=b.onnx", ("detection", "model"), "models/a=b.onnx"),  # split at the first '='
    (" input.camera = freiburg2 ", ("input", "camera"), "freiburg2"),
])
def test_set_strings_parse_as_yaml_values(override, key, value):
    cfg = load_config(None, [override])
    got = getattr(getattr(cfg, key[0]), key[1])
    assert got == value and type(got) is type(value)


def test_parse_override_shape():
    assert parse_override("odometry.method=dvo") == {"odometry": {"method": "dvo"}}


def test_dump_load_round_trip_of_a_resolved_config(tmp_path):
    overrides = ["input.max_difference=0.0137", "keyframes.max_frames=17", "loops.enabled=false",
                 "detection.dynamic_classes=[person, car]", "detection.model=/some where/m.onnx",
                 "input.camera=bonn"]
    cfg = load_config(None, overrides)
    path = write(tmp_path, dump_config(cfg), "resolved.yaml")
    again = load_config(path)
    assert again == cfg
    assert dump_config(again) == dump_config(cfg)  # the run folder compares the text on resume
    # Every key of the config is in the dump, and nothing else.
    dumped = config_to_dict(cfg)
    assert sorted(f"{s}.{k}" for s in dumped for k in dumped[s]) == sorted(all_keys())


def test_every_default_passes_its_own_checks():
    # A default outside its field's range or choices would make every dumped config unloadable.
    cfg = DynSlamConfig()
    assert config_from_yaml(dump_config(cfg)) == cfg
    for section in dataclasses.fields(cfg):
        for f in dataclasses.fields(getattr(cfg, section.name)):
            value = getattr(getattr(cfg, section.name), f.name)
            meta = f.metadata
            assert "help" in meta, f"{section.name}.{f.name} has no help text"
            if "choices" in meta:
                assert value in meta["choices"], f"{section.name}.{f.name}"
            if "min" in meta and not isinstance(value, list):
                assert value >= meta["min"], f"{section.name}.{f.name}"
            if "max" in meta and not isinstance(value, list):
                assert value <= meta["max"], f"{section.name}.{f.name}"


@pytest.mark.parametrize("text, expected", [
    ("input: 5\n", "section 'input' must be a mapping"),
    ("- a\n- b\n", "top level must be a mapping"),
    ("input: {camera: auto\n", "not valid YAML"),
    ("date: 2020-13-45\n", "not valid YAML"),
    ("? [1, 2]\n: 3\n", "not valid YAML"),  # unhashable key
    ("1: 2\n", "unknown config key '1'"),
])
def test_malformed_yaml_files(tmp_path, text, expected):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert expected in str(err.value)
    assert path in str(err.value)


def test_missing_unreadable_and_binary_config_files(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(str(tmp_path / "nope.yaml"))
    with pytest.raises(ConfigError, match="is a folder"):
        load_config(str(tmp_path))
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(b"\xff\xfe\x00\x81input: 1")
    with pytest.raises(ConfigError, match="not a text file"):
        load_config(str(binary))


def test_empty_file_and_empty_sections_are_defaults(tmp_path):
    assert load_config(write(tmp_path, "")) == DynSlamConfig()
    assert load_config(write(tmp_path, "input:\nrun:\n")) == DynSlamConfig()
    assert load_config(write(tmp_path, "\ufeff# only a comment\n")) == DynSlamConfig()


def test_describe_keys_lists_every_key_with_choices_and_ranges():
    from dynslam.config import describe_keys

    text = describe_keys()
    for key in all_keys():
        assert f"  {key.split('.')[1]}: " in text
    assert "  threads: 1 [1..]" in text or "  threads: 2 [1..]" in text
    assert "[auto|freiburg1|freiburg2|freiburg3|ros_default|bonn]" in text
