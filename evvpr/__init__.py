"""evvpr: the Event-VPR trainer and evaluator (EST → cropped ResNet → NetVLAD, triplet ranking loss)."""

__version__ = "0.1.0"
