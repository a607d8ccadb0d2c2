import tomllib

import pytest

from evprep.errors import ConfigError
from evvpr.config import Config, config_from_dict, load_config, parse_override, resolve_from_manifest, to_toml


def test_defaults_are_the_reference_values():
    c = Config()
    assert (c.model.representation, c.model.backbone, c.model.clusters, c.model.channels) == ("est", "resnet34", 64, 9)
    assert c.mining.margin == 0.1 and c.mining.distance == "l2"
    assert c.mining.lambda_m is None  # from the manifest


def test_file_then_set_overrides(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[model]\nbackbone = "resnet18"\nclusters = 16\n[train]\nlr = 0.001\n')
    c = load_config(f, ["train.lr=1e-5", "model.representation=ef", "eval.recall_n=[1, 3]", "train.amp=false"])
    assert c.model.backbone == "resnet18" and c.model.clusters == 16
    assert c.train.lr == 1e-5 and c.model.representation == "ef" and c.eval.recall_n == (1, 3)
    assert c.train.amp is False


def test_int_accepted_for_float_and_string_without_quotes():
    assert parse_override("train.lr=1") == ("train", "lr", 1)
    assert load_config(None, ["train.lr=1"]).train.lr == 1.0
    assert parse_override("model.backbone=vgg16") == ("model", "backbone", "vgg16")


@pytest.mark.parametrize(("override", "message"), [
    ("train.nope=1", "--set: [train]: unknown key 'nope'; known keys: optimizer, lr, momentum, "),
    ("bogus.key=1", "--set: unknown section [bogus]"),
    ("train.epochs=1.5", "--set: train.epochs: expected an integer, got 1.5"),
    ("model.backbone=resnet101", "--set: model.backbone: expected one of resnet18, resnet34, resnet50, vgg16, alexnet"),
    ("model.resize=224by224", "--set: model.resize: expected WIDTHxHEIGHT with positive integers, such as 346x260, "
                              "got '224by224'"),
    ("model.resize=224", "--set: model.resize: expected a string, got 224"),
    ("train.lr=0", "--set: train.lr: must be positive, got 0.0"),
    ("model.channels=1", "--set: model.channels: needs at least 2 time channels, got 1"),
    ("noequals", "--set: expected section.key=value, got 'noequals'"),
    ("model.backbone_cut=layer2", "--set: model.backbone_cut: expected one of layer4, layer3, got 'layer2'"),
    ("train.augment_shift_px=-1", "--set: train.augment_shift_px: must be 0 or more, got -1"),
    ("train.augment_drop=1", "--set: train.augment_drop: must be in [0, 1), got 1.0"),
    ("model.netvlad_init=v2", "--set: model.netvlad_init: expected one of paper, v1, got 'v2'"),
    ("model.est_measure=ref", "--set: model.est_measure: expected one of paper, reference, got 'ref'"),
])
def test_bad_values_are_config_errors(override, message):
    with pytest.raises(ConfigError) as err:
        load_config(None, [override], overrides_origin="--set")
    assert str(err.value).startswith(message)


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "none.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: not valid TOML"):
        load_config(bad)


def test_manifest_fills_only_what_is_unset():
    c = load_config(None, ["mining.hard_negatives=3"])
    r = resolve_from_manifest(c, {"lambda_m": 10, "delta_m": 25, "phi_m": 60, "random_negatives": 500,
                                  "hard_negatives": 10})
    assert (r.mining.lambda_m, r.mining.delta_m, r.eval.phi_m) == (10.0, 25.0, 60.0)
    assert (r.mining.random_negatives, r.mining.hard_negatives) == (500, 3)
    with pytest.raises(ConfigError, match="the shard manifest has no threshold phi_m"):
        resolve_from_manifest(c, {"lambda_m": 10, "delta_m": 25, "random_negatives": 1, "hard_negatives": 1})


def test_toml_round_trip():
    c = resolve_from_manifest(load_config(None, ["model.weights=/a \"b\".pt", "eval.recall_n=[1,2]"]),
                              {"lambda_m": 10, "delta_m": 25, "phi_m": 20, "random_negatives": 5,
                               "hard_negatives": 2})
    again = config_from_dict(tomllib.loads(to_toml(c)))
    assert again == c


def test_pipeline_files_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "pipelines"
    paper = load_config(root / "event_vpr.toml")
    assert (paper.model.backbone, paper.model.clusters, paper.model.input) == ("resnet34", 64, "reference")
    tiny = load_config(root / "tiny.toml")
    assert tiny.model.backbone == "resnet18"


@pytest.mark.parametrize(("section", "values", "message"), [
    ("TrainConfig", {"lr": float("nan")}, "train.lr: must be a finite number, got nan"),
    ("TrainConfig", {"grad_clip": float("inf")}, "train.grad_clip: must be a finite number, got inf"),
    ("TrainConfig", {"epochs": -1}, "train.epochs: must be positive, got -1"),
    ("TrainConfig", {"seed": -1}, "train.seed: must be 0 or more, got -1"),
    ("TrainConfig", {"num_workers": -2}, "train.num_workers: must be 0 or more, got -2"),
    ("MiningConfig", {"margin": float("inf")}, "mining.margin: must be a finite number, got inf"),
    ("MiningConfig", {"hard_negatives": -1}, "mining.hard_negatives: must be positive, got -1"),
    ("MiningConfig", {"lambda_m": -3.0}, "mining.lambda_m: must be a positive number of metres, got -3.0"),
    ("EvalConfig", {"phi_m": float("nan")}, "eval.phi_m: must be a finite number, got nan"),
    ("EvalConfig", {"recall_n": (1, 0)}, "eval.recall_n: expected a list of positive integers"),
    ("ModelConfig", {"clusters": 0}, "model.clusters: must be positive, got 0"),
    ("ModelConfig", {"representation": "voxels"},
     "model.representation: expected one of est, est-fixed, evg, ef, 4ch, frames, got 'voxels'"),
    ("ModelConfig", {"crop": "10by10"},
     "model.crop: expected WIDTHxHEIGHT with positive integers, such as 346x260, got '10by10'"),
])
def test_an_invalid_section_cannot_be_built(section, values, message):
    import dataclasses

    import evvpr.config as config_module

    cls = getattr(config_module, section)
    with pytest.raises(ConfigError) as err:
        cls(**values)
    assert str(err.value) == message
    with pytest.raises(ConfigError):
        dataclasses.replace(cls(), **values)


def test_unknown_key_in_a_file_lists_the_sections_keys(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[eval]\nrecal_n = [1]\n")
    with pytest.raises(ConfigError) as err:
        load_config(f)
    assert str(err.value) == f"{f}: [eval]: unknown key 'recal_n'; known keys: phi_m, recall_n, no_positive, batch_size"


def test_sizes_are_width_by_height():
    from evvpr.config import ModelConfig, size_or_none
    from evvpr.representations import InputTransform

    assert size_or_none("128x96", "model.resize") == (128, 96) and size_or_none("none", "model.resize") is None
    transform = InputTransform(ModelConfig(input="custom", resize="128x96"), (346, 260))
    assert transform.resize == (96, 128)  # the tensor's (H, W)


def test_paper_config_uses_the_paper_forms_and_the_small_configs_keep_todays():
    """pipelines/event_vpr.toml: eq. 7 NetVLAD and eq. 5 EST; the quickstart, tiny and sample configs pin the
    reference forms their documented results were made with (also the dataclass defaults, so that a
    checkpoint saved before these keys existed loads as it was trained)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "pipelines"
    paper = load_config(root / "event_vpr.toml").model
    assert (paper.netvlad_init, paper.est_measure) == ("paper", "paper")
    for name in ("quickstart.toml", "tiny.toml", "learning.toml", "recipes/sample.toml"):
        model = load_config(root / name).model
        assert (model.netvlad_init, model.est_measure) == ("v1", "reference"), name
    assert (Config().model.netvlad_init, Config().model.est_measure) == ("v1", "reference")
