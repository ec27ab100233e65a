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
    vx, vy = vecs[..., 0], vecs[..., 1]
    vnorm = vecs.norm(dim=-1)  # [B, N]
    # channel 0/1: angle from v_b (columns) to v_a (rows)
    denom1 = vnorm[:, :, None] * vnorm[:, None, :] + EPS
    dot1 = vx[:, :, None] * vx[:, None, :] + vy[:, :, None] * vy[:, None, :]
    cross1 = vx[:, None, :] * vy[:, :, None] - vy[:, None, :] * vx[:, :, None]
    # channel 2/3: angle from v_b to d = c_b - c_a
    dx = ctrs[:, None, :, 0] - ctrs[:, :, None, 0]
    dy = ctrs[:, None, :, 1] - ctrs[:, :, None, 1]
    dist = torch.sqrt(dx * dx + dy * dy)
    denom2 = vnorm[:, None, :] * dist + EPS
    dot2 = vx[:, None, :] * dx + vy[:, None, :] * dy
    cross2 = vx[:, None, :] * dy - vy[:, None, :] * dx
    rpe = torch.stack(
        [dot1 / denom1, cross1 / denom1, dot2 / denom2, cross2 / denom2, dist * (2.0 / radius)],
        dim=1,
    )
    return rpe[0] if squeeze else rpe
