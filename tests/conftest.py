"""Shared fixtures (helpers live in ``tests/helpers``)."""

from __future__ import annotations

import pytest
import torch

from helpers.snn import lower_thresholds


@pytest.fixture
def small_detector():
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    torch.manual_seed(0)
    return lower_thresholds(SpikingBEVDetector(width=0.25, input_size=32, timesteps=4), 0.5)
