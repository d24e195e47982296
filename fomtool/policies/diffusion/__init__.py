"""Diffusion Policy (Chi et al.) conditioned on FSAE, as LeRobot lays it out."""

from fomtool.policies.diffusion.configuration_diffusion import DiffusionConfig
from fomtool.policies.diffusion.modeling_diffusion import DiffusionPolicy

__all__ = ["DiffusionConfig", "DiffusionPolicy"]
