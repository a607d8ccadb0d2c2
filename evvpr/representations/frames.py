"""Intensity frames as the network input (the NetVLAD-on-frames baseline): the frame nearest each bin."""

from __future__ import annotations

import torch
from torch import nn

from evvpr.batch import EventBatch


class Frames(nn.Module):
    """(B, H, W) frames in [0, 1] → (B, 1, H, W); the events of the batch are ignored."""

    out_channels = 1

    def __init__(self, sensor_size: tuple[int, int]):
        super().__init__()
        self.width, self.height = sensor_size

    def forward(self, batch: EventBatch) -> torch.Tensor:
        if batch.frames is None:
            raise ValueError("the frames representation needs a batch with frames (shards written with frames)")
        return batch.frames.float().unsqueeze(1)
