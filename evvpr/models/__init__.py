"""The Event-VPR network: backbones, NetVLAD and their composition."""

from evvpr.models.backbones import FEATURE_DIMS, build_backbone
from evvpr.models.netvlad import NetVLAD
from evvpr.models.network import EventVPRNet

__all__ = ["FEATURE_DIMS", "EventVPRNet", "NetVLAD", "build_backbone"]
