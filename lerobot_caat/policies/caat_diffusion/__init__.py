"""CAAT on Diffusion Policy with a transformer denoiser (``--policy.type=caat_diffusion``)."""

from lerobot_caat.policies.caat_diffusion.configuration_caat_diffusion import CAATDiffusionConfig

__all__ = ["CAATDiffusionConfig"]
