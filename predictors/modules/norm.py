"""Normalisation helpers."""

from __future__ import annotations

import math

from torch import nn


def group_norm(channels: int, num_groups: int) -> nn.GroupNorm:
    """``nn.GroupNorm`` over `channels` with ``gcd(num_groups, channels)`` groups (always valid)."""
    return nn.GroupNorm(math.gcd(num_groups, channels), channels)
