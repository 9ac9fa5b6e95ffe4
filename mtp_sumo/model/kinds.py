"""The model kinds of the prediction benchmark and their display names (no torch import here)."""

MODEL_KINDS = ("mtp", "mtp-fc", "gru", "mfp")
DISPLAY_NAMES = {"mtp": "MTP", "mtp-fc": "MTP-fc", "gru": "GRU", "mfp": "MFP", "cv": "CV"}
