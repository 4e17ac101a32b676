"""CAAT policies: ``caat_act``, ``caat_diffusion`` and ``caat_pi0``."""
