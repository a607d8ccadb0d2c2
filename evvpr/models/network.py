"""EventVPRNet: representation → crop/resize → cropped backbone → NetVLAD → global descriptor.

The backbone runs in the channels-last memory layout: on CPU its convolutions are faster so (the forward pass
of ResNet18 at 96×128, batch 16, on 2 cores: 92 ms instead of 118 ms), and on CUDA under AMP too."""

from __future__ import annotations

import torch
from torch import nn

from evvpr.batch import EventBatch
from evvpr.config import ModelConfig
from evvpr.models.backbones import build_backbone
from evvpr.models.netvlad import NetVLAD
from evvpr.representations import InputTransform, build_event_resize, build_representation


class EventVPRNet(nn.Module):
    def __init__(self, config: ModelConfig, sensor_size: tuple[int, int], *, init: bool = True):
        super().__init__()
        self.event_resize = build_event_resize(config, sensor_size)
        grid_size = self.event_resize.output_size if self.event_resize is not None else sensor_size
        self.representation = build_representation(config, grid_size, init=init)
        self.input_transform = InputTransform(config, sensor_size)
        self.backbone, dim = build_backbone(config.backbone, self.representation.out_channels, config.weights,
                                                    config.backbone_cut)
        self.backbone.to(memory_format=torch.channels_last)
        self.netvlad = NetVLAD(config.clusters, dim, form=config.netvlad_init)

    @property
    def descriptor_dim(self) -> int:
        return self.netvlad.out_dim

    def local_features(self, batch: EventBatch) -> torch.Tensor:
        """(B, D, h, w) backbone features (what NetVLAD aggregates; used for its k-means initialisation)."""
        # the representation always runs in float32: under AMP the kernel MLP (and the fast EST's table)
        # would otherwise be evaluated in bfloat16, three significant digits
        if self.event_resize is not None:
            batch = self.event_resize(batch)
        with torch.autocast(device_type=batch.events.device.type, enabled=False):
            grid = self.representation(batch)
        return self.backbone(self.input_transform(grid).contiguous(memory_format=torch.channels_last))

    def forward(self, batch: EventBatch) -> torch.Tensor:
        return self.netvlad(self.local_features(batch))
