"""The 5-channel relative pose encoding (RPE) over actor and lane tokens (section 1.2).

Tokens are ordered [actors, lanes]; centres ``c`` and headings ``v`` are in the scene frame. For
entry ``[a, b]`` (FusionNet reads it as the edge from key token ``a`` to query token ``b``):

0. ``cos(theta_a - theta_b)``
1. ``sin(theta_a - theta_b)``
2. cos of the angle from ``v_b`` to ``c_b - c_a``
3. sin of that angle
4. ``|c_b - c_a| * 2 / radius`` (radius 100 m, so distance / 50; no clipping)

Each cosine / sine is a dot / cross product divided by the product of norms plus 1e-10, so the
diagonal is (1, 0, 0, 0, 0). Computed batched in torch at collate time (after augmentation),
which costs far less than storing ``5 N^2`` floats per scene in the cache.
"""

from __future__ import annotations

import torch

EPS = 1e-10
RADIUS = 100.0


def _cos_sin(v1: torch.Tensor, v2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """cos and sin of the angle from ``v1`` to ``v2`` (broadcast ``[..., 2]``)."""
    norm = v1.norm(dim=-1) * v2.norm(dim=-1) + EPS
    dot = v1[..., 0] * v2[..., 0] + v1[..., 1] * v2[..., 1]
    cross = v1[..., 0] * v2[..., 1] - v1[..., 1] * v2[..., 0]
    return dot / norm, cross / norm


def relative_pose_encoding(
    ctrs: torch.Tensor, vecs: torch.Tensor, radius: float = RADIUS
) -> torch.Tensor:
    """RPE ``[B, 5, N, N]`` from scene-frame token centres and headings ``[B, N, 2]``.

    Unbatched ``[N, 2]`` inputs give ``[5, N, N]``. Padded tokens (zero vectors) give zeros in
    the angle channels; mask them downstream.
    """
    squeeze = ctrs.dim() == 2
    if squeeze:
        ctrs, vecs = ctrs[None], vecs[None]
    v_key = vecs[:, :, None]  # token a (rows)
    v_query = vecs[:, None, :]  # token b (columns)
    offset = ctrs[:, None, :] - ctrs[:, :, None]  # [B, a, b] = c_b - c_a
    cos1, sin1 = _cos_sin(v_query, v_key)
    cos2, sin2 = _cos_sin(v_query.expand_as(offset), offset)
    dist = offset.norm(dim=-1) * 2.0 / radius
    rpe = torch.stack([cos1, sin1, cos2, sin2, dist], dim=1)
    return rpe[0] if squeeze else rpe
