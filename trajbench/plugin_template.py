"""`trajbench new-predictor NAME --out DIR`: a complete outside predictor plugin package.

The package has its own ``pyproject.toml`` with a ``trajbench.predictors`` entry point, a small
model (an MLP over each agent's history plus a masked max-pool over the other agents of its
scene) that reads the shared features and returns a `Forecast`, its typed config dataclass, a
loss built from `trajbench.losses`, and a test. ``examples/my_predictor/`` is this template for
the name ``my_predictor``; a test keeps the two identical.
"""

from __future__ import annotations

import keyword
import re
from pathlib import Path
from string import Template

PYPROJECT = '''\
[build-system]
requires = ["setuptools>=68"]
build-backend = "setuptools.build_meta"

[project]
name = "trajbench-$dist"
version = "0.1.0"
description = "$title: a trajbench predictor plugin"
requires-python = ">=3.11"
dependencies = ["trajbench"]

[project.optional-dependencies]
test = ["pytest>=8"]

# this line is what makes `trajbench list` find the predictor after `pip install`
[project.entry-points."trajbench.predictors"]
$name = "$name:make_$name"

[tool.setuptools]
packages = ["$name"]
'''

MODEL = '''\
"""$title: a minimal trajbench predictor (an MLP over each agent's history, AV1 layout)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from trajbench.forecast import Forecast, Predictor
from trajbench.losses import (
    last_valid_step,
    max_margin_classification,
    smooth_l1_regression,
    winner_take_all,
)


@dataclass(frozen=True)
class ${cls}Config:
    """Sizes of the model (the defaults match the AV1 feature layout: 3 x 20 history)."""

    in_actor: int = 3  # channels of agents/history (AV1: dx, dy, valid)
    t_obs: int = 20  # observed steps of agents/history
    t_fut: int = 30  # predicted steps
    num_modes: int = 6
    hidden: int = 128
    cls_coef: float = 0.1


class $cls(Predictor):
    """Per agent: history MLP, scene context by a masked max-pool, K trajectories + scores."""

    config_class = ${cls}Config
    layout = "av1"
    consumes = ("agents/history", "agents/mask")

    def __init__(self, config: ${cls}Config | None = None) -> None:
        super().__init__()
        self.config = cfg = config or ${cls}Config()
        h, k, t = cfg.hidden, cfg.num_modes, cfg.t_fut
        self.encode = nn.Sequential(
            nn.Linear(cfg.in_actor * cfg.t_obs, h), nn.LayerNorm(h), nn.ReLU(), nn.Linear(h, h)
        )
        self.decode = nn.Sequential(nn.Linear(2 * h, h), nn.ReLU(), nn.Linear(h, k * (t * 2 + 1)))

    def forward(self, batch) -> Forecast:
        mask = batch["agents", "mask"].bool()  # [B, A]
        history = batch["agents", "history"].float()  # [B, A, C, T_obs], agent-local frame
        b, a = mask.shape
        feat = self.encode(history.flatten(2))  # [B, A, h]
        pooled = feat.masked_fill(~mask[..., None], float("-inf")).amax(dim=1, keepdim=True)
        context = torch.where(torch.isfinite(pooled), pooled, 0.0).expand(b, a, -1)
        out = self.decode(torch.cat([feat, context], dim=-1))
        k, t = self.config.num_modes, self.config.t_fut
        trajs = out[..., : k * t * 2].reshape(b, a, k, t, 2)  # agent-local frame
        probs = torch.softmax(out[..., k * t * 2 :], dim=-1)  # [B, A, K]
        return Forecast(trajs=trajs, probs=probs)

    def loss(self, forecast: Forecast, batch) -> dict[str, torch.Tensor]:
        """Winner-take-all smooth-L1 plus the max-margin score loss, over the real agents."""
        mask = batch["agents", "mask"].bool()
        pred, prob = forecast.trajs[mask], forecast.probs[mask]  # [N, K, T, 2], [N, K]
        gt = batch["agents", "future"][mask].to(pred.dtype)  # [N, T, 2], agent-local frame
        valid = batch["agents", "future_mask"][mask].bool()  # [N, T]
        last, usable = last_valid_step(valid)  # agents with no valid future step are left out
        pred, prob, gt = pred[usable], prob[usable], gt[usable]
        valid, last = valid[usable], last[usable]
        best, dist = winner_take_all(pred, gt, last)
        reg = smooth_l1_regression(pred, best, gt, valid)
        cls = max_margin_classification(prob, dist, best)
        return {"loss": reg + self.config.cls_coef * cls, "reg_loss": reg, "cls_loss": cls}


def make_$name(config: ${cls}Config) -> $cls:
    """$title: history MLP + scene max-pool (a trajbench plugin template)."""
    return $cls(config)


make_$name.config_class = ${cls}Config
'''

TEST = '''\
"""$title: forward shapes and a short fit on a synthetic batch from trajbench."""

from __future__ import annotations

import torch
from $name import $cls, ${cls}Config

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter, SyntheticConfig
from trajbench.registry import PREDICTORS


def _batch(tmp_path):
    generate("av1", tmp_path / "data", 4, seed=1, split="train", progress=False)
    adapter = SyntheticAdapter(SyntheticConfig(map_radius=20.0))
    report = preprocess(adapter, tmp_path / "data", "train", tmp_path / "cache", progress=False)
    ds = SceneDataset(report.cache_dir)
    return collate_scenes([ds[i] for i in range(len(ds))])


def test_registered_through_the_entry_point():
    assert isinstance(PREDICTORS.get("$name").build(), $cls)


def test_forward_shapes_and_loss_decreases(tmp_path):
    torch.manual_seed(0)
    batch = _batch(tmp_path)
    model = $cls(${cls}Config())
    out = model(batch)
    b, a = batch["agents", "mask"].shape
    assert out.trajs.shape == (b, a, 6, 30, 2) and out.probs.shape == (b, a, 6)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss = model.loss(model(batch), batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0]
'''

README = '''\
# trajbench-$dist

$title, a trajbench predictor plugin made by `trajbench new-predictor $name`.

```bash
pip install -e .            # registers the entry point
trajbench list              # shows $name
pytest tests                # its own test
trajbench compare --predictors $name --scale smoke   # beside dgfnet and the baselines
```

Edit `$name/__init__.py`: the config dataclass, the model (`forward` returns a `Forecast` with
trajectories `[B, A, K, T, 2]` in each agent's local frame and probabilities `[B, A, K]`) and
its `loss`.
'''

NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")


def template_files(name: str) -> dict[str, str]:
    """``{relative path: text}`` of the plugin package for predictor `name`."""
    if not NAME_RE.match(name) or keyword.iskeyword(name):
        raise ValueError(f"{name!r} is not a valid predictor name: use lower-case letters, "
                         "digits and underscores, starting with a letter")
    values = {
        "name": name,
        "dist": name.replace("_", "-"),
        "cls": "".join(part.capitalize() for part in name.split("_")),
        "title": " ".join(name.split("_")).capitalize(),
    }
    return {
        "pyproject.toml": Template(PYPROJECT).substitute(values),
        f"{name}/__init__.py": Template(MODEL).substitute(values),
        f"tests/test_{name}.py": Template(TEST).substitute(values),
        "README.md": Template(README).substitute(values),
    }


def write_template(name: str, out: str | Path, force: bool = False) -> list[Path]:
    """Write the package for `name` into `out`; refuses to overwrite files unless `force`."""
    out = Path(out)
    files = template_files(name)
    existing = [out / rel for rel in files if (out / rel).exists()]
    if existing and not force:
        raise FileExistsError(f"{existing[0]} exists (use --force to overwrite)")
    written = []
    for rel, text in files.items():
        path = out / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        written.append(path)
    return written
