"""The one config loader: nested groups, the settings of earlier versions, unknown fields and bad
values (each message names the file and the field), and the one merge used by the pipeline and
the evaluation harness; the one ablation table."""
from __future__ import annotations

import json
from dataclasses import fields as dataclass_fields
from dataclasses import replace
from pathlib import Path

import pytest

from conftest import TINY_CONFIG, tiny_calibration_config

from lsq_calib.ablations import ABLATIONS, REMOVED, ablation_overrides, parse_ablations, with_ablations
from lsq_calib.config import CalibrationConfig, user_fields
from lsq_calib.config_file import MOVED, apply_overrides, merge_config_file, nested, read_config_file
from lsq_calib.datasets.synthetic import PRESETS
from lsq_calib.errors import ConfigError, InputError
from lsq_calib.eval import EvalConfig
from lsq_calib.odometry import OdometryConfig
from lsq_calib.pipeline import RunConfig


def write(tmp_path: Path, text: str, name: str = "c.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_tiny_file_gives_the_tiny_config_in_code() -> None:
    config = merge_config_file(RunConfig(), TINY_CONFIG)
    assert config.calibration == tiny_calibration_config()
    assert config.synthetic == replace(PRESETS["default"], n_frames=3, image_scale=0.25, supersample=1,
                                       lidar_azimuth_step_deg=0.6)
    assert merge_config_file(EvalConfig(), TINY_CONFIG).calibration == tiny_calibration_config()


def test_nested_groups_reach_both_configs_the_same_way(tmp_path: Path) -> None:
    path = write(tmp_path, "calibration:\n  schedule: {max_rounds: 2, pyramid_scales: [0.5, 1]}\n"
                           "  image: {edges: false}\n  map: {voxel_size_m: 0.3}\n  seed: 1\n"
                           "odometry: {window_size: 4, voxel_sizes: [0.5, 0.2]}\nsynthetic: {n_frames: 4}\n")
    run, ev = merge_config_file(RunConfig(), path), merge_config_file(EvalConfig(), path)
    for cal in (run.calibration, ev.calibration):
        assert cal.schedule.max_rounds == 2 and cal.schedule.pyramid_scales == (0.5, 1.0)  # list -> tuple of floats
        assert cal.image.edges is False and cal.map.voxel_size_m == 0.3 and cal.seed == 1
        assert cal.depth == CalibrationConfig().depth  # untouched groups keep their defaults
    assert run.odometry == ev.odometry == replace(OdometryConfig(), window_size=4, voxel_sizes=(0.5, 0.2))
    assert run.synthetic.n_frames == 4 and run.synthetic.scene == PRESETS["default"].scene
    assert dict(ev.synthetic_overrides) == {"n_frames": 4}  # applied to every preset later
    # a second file merges into the first
    second = write(tmp_path, "calibration:\n  schedule: {max_frames: 5}\nsynthetic: {image_scale: 0.25}\n", "d.yaml")
    both = merge_config_file(ev, second)
    assert (both.calibration.schedule.max_rounds, both.calibration.schedule.max_frames) == (2, 5)
    assert dict(both.synthetic_overrides) == {"n_frames": 4, "image_scale": 0.25}
    # JSON works the same
    js = write(tmp_path, json.dumps({"calibration": {"depth": {"dense": False}}}), "c.json")
    assert merge_config_file(RunConfig(), js).calibration.depth.dense is False


def test_every_user_field_can_be_set_from_a_file(tmp_path: Path) -> None:
    defaults = CalibrationConfig()
    for name in user_fields():
        *groups, leaf = name.split(".")
        node = defaults
        for g in groups:
            node = getattr(node, g)
        value = getattr(node, leaf)
        text = json.dumps(nested({name: list(value) if isinstance(value, tuple) else value}))
        path = write(tmp_path, f'{{"calibration": {text}}}', "f.json")
        assert merge_config_file(EvalConfig(), path).calibration == defaults, name


@pytest.mark.parametrize("text, words", [
    ("calibration:\n  max_rounds: 2\n", ["calibration.max_rounds is now calibration.schedule.max_rounds"]),
    ("calibration:\n  appearance_iterations: 2\n  gradient_decoupling: false\n",
     ["calibration.appearance_iterations is now calibration.schedule.image_iterations",
      "calibration.gradient_decoupling is now calibration.schedule.decoupled"]),
    ("calibration:\n  reprojection: false\n", ["calibration.reprojection was removed", "reprojection term"]),
    ("calibration:\n  consistency_edge_window_px: 3\n", ["calibration.consistency_edge_window_px was removed",
                                                        "decisions"]),
    ("calibration:\n  photometric: rendered\n", ["calibration.experimental.rendered_photometric"]),
    ("proxy:\n  voxel_size: 0.3\n", ["proxy.voxel_size is now calibration.map.voxel_size_m"]),
    ("proxy:\n  neighbours: 8\n", ["proxy was removed", "calibration.map.voxel_size_m"]),
    ("calibration:\n  proxy: {voxel_size: 0.3}\n",
     ["calibration.proxy.voxel_size is now calibration.map.voxel_size_m"]),
    ("render:\n  footprint_sigma: 3.0\n", ["render was removed", "renderer runs with its defaults"]),
])
def test_settings_of_earlier_versions_say_where_they_went(tmp_path: Path, text: str, words: list[str]) -> None:
    path = write(tmp_path, text, "old.yaml")
    for load in (read_config_file, lambda p: merge_config_file(RunConfig(), p)):
        with pytest.raises(ConfigError) as info:
            load(path)
        message = str(info.value)
        assert message.startswith(f"{path}: ") and len(message.splitlines()) == 1
        for word in words:
            assert word in message


def test_every_moved_field_points_at_a_field_that_exists() -> None:
    fields = set(user_fields())
    top_level = {f.name for f in dataclass_fields(CalibrationConfig)}
    for old, new in MOVED.items():
        assert new.split(" ")[0] in fields, (old, new)
        assert old.split(".")[0] not in top_level, old  # an old name never shadows a group or field of today


@pytest.mark.parametrize("text, code, words", [
    ("calibration:\n  schedule: {max_roundz: 2}\n", 3, ["calibration.schedule", "max_roundz", "max_rounds?"]),
    ("calibration:\n  magic: {x: 1}\n", 3, ["calibration", "magic"]),
    ("odometry:\n  windowsize: 4\n", 3, ["odometry", "windowsize"]),
    ("synthetic:\n  n_framez: 3\n", 3, ["synthetic", "n_framez"]),
    ("nonsense: {}\n", 2, ["unknown config section", "nonsense"]),
    ("calibration: 3\n", 2, ["calibration", "mapping"]),
    ("- 1\n- 2\n", 2, ["mapping of sections"]),
    ("calibration: {schedule: [1, 2]}\n", 3, ["calibration.schedule must be a mapping"]),
])
def test_unknown_fields_and_sections_are_errors_naming_the_file(tmp_path: Path, text, code, words) -> None:
    path = write(tmp_path, text, "bad.yaml")
    with pytest.raises((ConfigError, InputError)) as info:
        read_config_file(path)
    assert info.value.exit_code == code and str(path) in str(info.value)
    for word in words:
        assert word in str(info.value)


@pytest.mark.parametrize("text, field", [
    ("calibration:\n  map: {voxel_size_m: .nan}\n", "calibration.map.voxel_size_m must be a finite number"),
    ("calibration:\n  schedule: {tol_rotation_deg: .inf}\n", "calibration.schedule.tol_rotation_deg"),
    ("calibration:\n  schedule: {max_rounds: '3'}\n", "calibration.schedule.max_rounds must be an integer"),
    ("calibration:\n  schedule: {max_rounds: 2.5}\n", "calibration.schedule.max_rounds must be an integer"),
    ("calibration:\n  schedule: {max_rounds: 0}\n", "calibration.schedule.max_rounds must be an integer >= 1"),
    ("calibration:\n  schedule: {decoupled: 1}\n", "calibration.schedule.decoupled must be true or false"),
    ("calibration:\n  schedule: {pyramid_scales: [0.5, .nan]}\n", "calibration.schedule.pyramid_scales"),
    ("calibration:\n  schedule: {pyramid_scales: 1.0}\n", "calibration.schedule.pyramid_scales must be a list"),
    ("calibration:\n  robust: {loss: magic}\n", "calibration.robust.loss"),
    ("odometry:\n  min_fitness: .nan\n", "odometry.min_fitness must be a finite number"),
    ("odometry:\n  window_size: 0\n", "odometry"),
    ("synthetic:\n  n_frames: 0\n", "synthetic: SyntheticConfig: n_frames must be >= 1"),
    ("synthetic:\n  noise_seed: x\n", "synthetic.noise_seed must be an integer or null"),
])
def test_bad_values_name_the_file_and_the_field(tmp_path: Path, text: str, field: str) -> None:
    path = write(tmp_path, text, "bad.yaml")
    with pytest.raises(ConfigError) as info:
        merge_config_file(EvalConfig(), path)
    assert str(info.value).startswith(f"{path}: ") and field in str(info.value)


def test_missing_and_unparsable_files_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="config file not found"):
        read_config_file(tmp_path / "nowhere.yaml")
    with pytest.raises(InputError, match="cannot parse config"):
        read_config_file(write(tmp_path, "calibration: [unclosed\n"))
    assert read_config_file(write(tmp_path, "")) == {}
    assert merge_config_file(RunConfig(), write(tmp_path, "calibration:\nodometry: {}\n")) == RunConfig()


def test_apply_overrides_is_the_merge_of_nested_mappings() -> None:
    config = apply_overrides(CalibrationConfig(), {"schedule": {"max_rounds": 2}, "seed": 3}, "calibration")
    assert config == replace(CalibrationConfig(), schedule=replace(CalibrationConfig().schedule, max_rounds=2), seed=3)
    assert apply_overrides(CalibrationConfig(), {}, "calibration") == CalibrationConfig()
    assert nested({"schedule.decoupled": False, "depth.dense": False, "seed": 1}) == {
        "schedule": {"decoupled": False}, "depth": {"dense": False}, "seed": 1}


# ------------------------------------------------------------------------------ the ablation table
def test_ablation_table_sets_the_nested_fields() -> None:
    base = CalibrationConfig()
    expected = {
        "full": base,
        "base": replace(base, schedule=replace(base.schedule, decoupled=False), depth=replace(base.depth, dense=False)),
        "no-decoupling": replace(base, schedule=replace(base.schedule, decoupled=False)),
        "no-dense-depth": replace(base, depth=replace(base.depth, dense=False)),
        "no-soft-mask": replace(base, depth=replace(base.depth, soft_mask=False)),
        "no-edges": replace(base, image=replace(base.image, edges=False)),
        "rendered-photometric": replace(base, experimental=replace(base.experimental, rendered_photometric=True)),
        "no-grid-start": replace(base, schedule=replace(base.schedule, coarse_search_step_deg=0.0)),
    }
    assert list(ABLATIONS) == list(expected)
    for name, config in expected.items():
        assert with_ablations(base, [name]) == config, name
        assert EvalConfig().ablation_config(name) == config, name
    # on top of what the configuration already is
    tiny = tiny_calibration_config()
    off = with_ablations(tiny, ["no-dense-depth", "no-edges"])
    assert off.schedule == tiny.schedule and not off.depth.dense and not off.image.edges
    assert off.active_terms == ("sparse_depth", "photo_consistency")


def test_ablation_names_are_parsed_and_checked() -> None:
    assert parse_ablations("no-decoupling, no-soft-mask") == ("no-decoupling", "no-soft-mask")
    assert ablation_overrides(parse_ablations("no-decoupling, no-soft-mask")) == {
        "schedule.decoupled": False, "depth.soft_mask": False}
    assert parse_ablations(None) == () and parse_ablations(" , ") == ()
    with pytest.raises(ConfigError, match="'no-magic' is not known.*no-soft-mask"):
        parse_ablations("no-magic")
    assert "no-reprojection" in REMOVED
    for check in (lambda: parse_ablations("no-edges,no-reprojection"), lambda: EvalConfig(ablations=("no-reprojection",))):
        with pytest.raises(ConfigError, match="'no-reprojection' was removed: the reprojection term was removed"):
            check()
