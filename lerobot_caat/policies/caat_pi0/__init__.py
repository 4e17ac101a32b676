"""CAAT on pi0 (``--policy.type=caat_pi0``; needs the ``pi`` extra: transformers)."""

from lerobot_caat.policies.caat_pi0.configuration_caat_pi0 import CAATPI0Config

__all__ = ["CAATPI0Config"]
