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

    Unbatched ``[N, 2]`` inputs give ``[5, N, N]``. Rows and columns of padded tokens (zero
    centre and heading) hold meaningless values; mask them downstream.
    """
    squeeze = ctrs.dim() == 2
    if squeeze:
        ctrs, vecs = ctrs[None], vecs[None]
    b, n, _ = ctrs.shape
    out = ctrs.new_empty((b, 5, n, n))
    vx, vy = vecs[..., 0], vecs[..., 1]
    vnorm = vecs.norm(dim=-1)  # [B, N]
    perp = torch.stack([-vy, vx], dim=-1)  # v rotated by +90 deg
    # channels 0/1: angle from v_b (columns) to v_a (rows)
    denom = torch.baddbmm(ctrs.new_full((1, 1, 1), EPS), vnorm[:, :, None], vnorm[:, None, :])
    torch.div(torch.bmm(vecs, vecs.transpose(1, 2)), denom, out=out[:, 0])
    torch.div(torch.bmm(vecs, perp.transpose(1, 2)), denom, out=out[:, 1])
    # channels 2/3: angle from v_b to d = c_b - c_a; channel 4: |d| * 2 / radius
    dx = ctrs[:, None, :, 0] - ctrs[:, :, None, 0]
    dy = ctrs[:, None, :, 1] - ctrs[:, :, None, 1]
    dist = torch.hypot(dx, dy, out=out[:, 4])
    denom = torch.mul(dist, vnorm[:, None, :], out=denom).add_(EPS)
    torch.addcmul(dx * vx[:, None, :], dy, vy[:, None, :], out=out[:, 2]).div_(denom)
    torch.addcmul(dy * vx[:, None, :], dx, -vy[:, None, :], out=out[:, 3]).div_(denom)
    out[:, 4].mul_(2.0 / radius)
    return out[0] if squeeze else out
