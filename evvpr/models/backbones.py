"""Cropped torchvision backbones (DESIGN §6): first convolution adapted to the representation's channels,
pooling and classifier removed, so the output is the w × h × D local feature map."""

from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from torch import nn

from evprep.errors import ConfigError

# feature dimension D of each cropped backbone
FEATURE_DIMS = {"resnet18": 512, "resnet34": 512, "resnet50": 2048, "vgg16": 512, "alexnet": 256}
#: ResNet stages a backbone may end after: "layer4" is the paper's (avgpool + fc removed); "layer3" crops one
#: stage more (stride 16 instead of 32, the "conv4" cut of the VPR benchmarks): twice the feature map per
#: side, a quarter of the parameters, for small inputs where layer4 would leave NetVLAD a 2×2 map.
RESNET_CUTS = ("layer4", "layer3")


def _load_weights(model: nn.Module, path: str) -> None:
    """Load a local state_dict (e.g. torchvision's ImageNet file); a first conv of another shape is skipped
    because it is replaced anyway."""
    file = Path(path)
    if not file.is_file():
        raise ConfigError("no such weights file", path=file, where="model.weights")
    try:
        state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a file that is not a state_dict
        raise ConfigError(f"cannot read a state_dict: {err}", path=file, where="model.weights") from None
    if isinstance(state, dict) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ConfigError("expected a state_dict (a mapping of parameter names to tensors)", path=file)
    own = model.state_dict()
    compatible = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    missing = [k for k in own if k not in compatible]
    if len(missing) > 4:  # first conv (+bias) and the classifier may legitimately differ
        raise ConfigError(f"does not match the backbone: {len(missing)} parameters missing or of another shape, "
                          f"e.g. {missing[0]}", path=file, where="model.weights")
    model.load_state_dict(compatible, strict=False)


def build_backbone(name: str, in_channels: int, weights: str = "", cut: str = "layer4") -> tuple[nn.Module, int]:
    """(module mapping (B, in_channels, H, W) → (B, D, h, w), D); ``cut`` is the last ResNet stage kept."""
    if name not in FEATURE_DIMS:
        raise ConfigError(f"unknown backbone {name!r}; expected one of {', '.join(FEATURE_DIMS)}",
                          where="model.backbone")
    model = getattr(torchvision.models, name)(weights=None)
    if weights:
        _load_weights(model, weights)
    if name.startswith("resnet"):
        # the reference replaces the stem: 7×7, stride 2, no bias, random init
        model.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
        layers = [model.conv1, model.bn1, model.relu, model.maxpool, model.layer1, model.layer2, model.layer3]
        if cut == "layer3":
            return nn.Sequential(*layers), FEATURE_DIMS[name] // 2
        return nn.Sequential(*layers, model.layer4), FEATURE_DIMS[name]
    if cut != "layer4":
        raise ConfigError(f"only ResNet backbones can be cut at {cut}", where="model.backbone_cut")
    features = model.features
    first = features[0]
    features[0] = nn.Conv2d(in_channels, first.out_channels, kernel_size=first.kernel_size, stride=first.stride,
                            padding=first.padding)
    # crop at the last convolution: drop its ReLU and the final max-pool [ref, Nanne]
    return nn.Sequential(*list(features.children())[:-2]), FEATURE_DIMS[name]
