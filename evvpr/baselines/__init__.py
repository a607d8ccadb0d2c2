"""Baselines of the paper's comparison (Table 3): SeqSLAM here; NetVLAD on frames is the trainer with
``model.representation = "frames"``."""
