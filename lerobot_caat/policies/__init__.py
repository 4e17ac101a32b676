"""CAAT policies: ``caat_act`` (and, as they land, ``caat_diffusion`` and ``caat_pi0``)."""
