"""Forecasting baselines DF³ is compared against: copy-last and a DINO-Foresight-style predictor + DPT head."""

from df3.baselines.copy_last import CopyLast
from df3.baselines.dpt import DPTHead
from df3.baselines.foresight import ForesightForecaster, default_layers

__all__ = ["CopyLast", "DPTHead", "ForesightForecaster", "default_layers"]
