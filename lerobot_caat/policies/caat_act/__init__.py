"""CAAT on ACT (``--policy.type=caat_act``)."""

from lerobot_caat.policies.caat_act.configuration_caat_act import CAATACTConfig

__all__ = ["CAATACTConfig"]
