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
    ("train.nope=1", "--set: unknown key train.nope; expected one of"),
    ("bogus.key=1", "--set: unknown section [bogus]"),
    ("train.epochs=1.5", "train.epochs: expected an integer, got 1.5"),
    ("model.backbone=resnet101", "model.backbone: expected one of resnet18, resnet34, resnet50, vgg16, alexnet"),
    ("model.resize=224by224", "model.resize: expected 'none' or HEIGHTxWIDTH such as 224x224, got '224by224'"),
    ("model.resize=224", "model.resize: expected a string, got 224"),
    ("train.lr=0", "train.lr: must be positive, got 0.0"),
    ("model.channels=1", "model.channels: needs at least 2 time channels, got 1"),
    ("noequals", "--set: expected section.key=value, got 'noequals'"),
    ("model.backbone_cut=layer2", "model.backbone_cut: expected one of layer4, layer3, got 'layer2'"),
    ("train.augment_shift_px=-1", "train.augment_shift_px: must be 0 or more, got -1"),
    ("train.augment_drop=1", "train.augment_drop: must be in [0, 1), got 1.0"),
    ("model.netvlad_init=v2", "model.netvlad_init: expected one of paper, v1, got 'v2'"),
    ("model.est_measure=ref", "model.est_measure: expected one of paper, reference, got 'ref'"),
])
def test_bad_values_are_config_errors(override, message):
    with pytest.raises(ConfigError) as err:
        load_config(None, [override])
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


def test_paper_config_uses_the_paper_forms_and_the_small_configs_keep_todays():
    """pipelines/event_vpr.toml: eq. 7 NetVLAD and eq. 5 EST; the quickstart, tiny and sample configs pin the
    reference forms their documented results were made with (also the dataclass defaults, so that a
    checkpoint saved before these keys existed loads as it was trained)."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "pipelines"
    paper = load_config(root / "event_vpr.toml").model
    assert (paper.netvlad_init, paper.est_measure) == ("paper", "paper")
    for name in ("quickstart.toml", "tiny.toml", "recipes/sample.toml"):
        model = load_config(root / name).model
        assert (model.netvlad_init, model.est_measure) == ("v1", "reference"), name
    assert (Config().model.netvlad_init, Config().model.est_measure) == ("v1", "reference")
