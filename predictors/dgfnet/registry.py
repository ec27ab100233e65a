"""Registry entries: the full model and the five ablation rows of section 2.4.

Every factory has its own `DGFNetConfig` subclass whose defaults are that row's switches, so
``PREDICTORS.get(name).build()`` gives the row and keyword overrides still work.
"""

from __future__ import annotations

from dataclasses import dataclass

from trajbench.registry import PREDICTORS

from .config import DGFNetConfig
from .model import DGFNet


@dataclass(frozen=True)
class DGFNetSceneBaseConfig(DGFNetConfig):
    """Scene-Base: scene-centric branch only, final decoder on X̂ (128)."""

    agent_branch: bool = False
    dm: bool = False
    ffi: bool = False
    sff: bool = False


@dataclass(frozen=True)
class DGFNetAgentBaseConfig(DGFNetConfig):
    """Agent-Base: agent-centric branch only, final decoder on Â (128)."""

    scene_branch: bool = False
    dm: bool = False
    ffi: bool = False
    sff: bool = False


@dataclass(frozen=True)
class DGFNetSFFConfig(DGFNetConfig):
    """w/ SFF: both branches, final decoder on [Â; X̂] (256)."""

    dm: bool = False
    ffi: bool = False


@dataclass(frozen=True)
class DGFNetFFISFFConfig(DGFNetConfig):
    """w/ FFI+SFF: the full model with the difficulty masker disabled."""

    dm: bool = False


@dataclass(frozen=True)
class DGFNetDMSFFConfig(DGFNetConfig):
    """w/ DM+SFF: first stage, masker and future encoder, no FFI; final decoder on [Â; F̂]."""

    ffi: bool = False


@PREDICTORS.register("dgfnet", config=DGFNetConfig)
def dgfnet(config: DGFNetConfig) -> DGFNet:
    """DGFNet (RA-L 2025): difficulty masker, FFI and SFF on agent- and scene-centric branches."""
    return DGFNet(config)


@PREDICTORS.register("dgfnet_scene_base", config=DGFNetSceneBaseConfig)
def dgfnet_scene_base(config: DGFNetConfig) -> DGFNet:
    """DGFNet ablation Scene-Base: scene-centric encoders and interaction only."""
    return DGFNet(config)


@PREDICTORS.register("dgfnet_agent_base", config=DGFNetAgentBaseConfig)
def dgfnet_agent_base(config: DGFNetConfig) -> DGFNet:
    """DGFNet ablation Agent-Base: agent-centric encoders and fusion transformer only."""
    return DGFNet(config)


@PREDICTORS.register("dgfnet_sff", config=DGFNetSFFConfig)
def dgfnet_sff(config: DGFNetConfig) -> DGFNet:
    """DGFNet ablation w/ SFF: both branches concatenated into the final decoder."""
    return DGFNet(config)


@PREDICTORS.register("dgfnet_ffi_sff", config=DGFNetFFISFFConfig)
def dgfnet_ffi_sff(config: DGFNetConfig) -> DGFNet:
    """DGFNet ablation w/ FFI+SFF: full model with the difficulty masker off."""
    return DGFNet(config)


@PREDICTORS.register("dgfnet_dm_sff", config=DGFNetDMSFFConfig)
def dgfnet_dm_sff(config: DGFNetConfig) -> DGFNet:
    """DGFNet ablation w/ DM+SFF: masked future features replace the scene stream, no FFI."""
    return DGFNet(config)

