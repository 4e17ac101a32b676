"""Names shared by the CAAT processor step and the policies."""

from enum import IntEnum

FUSION_MODES = ("caat", "concat", "gate")
SCALING_MODES = ("numerical", "binary", "learnable")
REFERENCE_MODES = ("first_frame", "key", "image")
TACTILE_ENCODERS = ("patch", "timm")
TACTILE_NORMALIZATIONS = ("symmetric", "none")
MASKED_TOKEN_FORMS = ("zero", "drop")

# Suffix of the batch key under which the processed no-contact reference of a tactile key travels.
REFERENCE_SUFFIX = ".reference"

# Set by the `caat_tactile_processor` step: the batch's tactile frames are already resized and normalised.
# Without it (processors loaded from a stock checkpoint) the policy applies the same transform itself.
TACTILE_PREPARED_KEY = "observation.caat_tactile_prepared"


class ModalityGroup(IntEnum):
    """Key groups of the partitioned readout: the paper's v, tau and Upsilon, plus the action tokens.

    The one vocabulary of core, backbones and tests. A value is also the group's column in per-group
    tensors (e.g. caat_pi0's (B, 4) readout scales).
    """

    CAMERA = 0  # camera tokens, weighted gamma_v(z)
    TACTILE = 1  # masked tactile tokens, weighted gamma_tau(z)
    PROPRIO = 2  # conditioning Upsilon, weight 1: state tokens (and diffusion's time, pi0's language tokens)
    ACTIONS = 3  # the action tokens themselves, weight 1 (caat_pi0's expert sees its own action tokens)


def reference_key(tactile_key: str) -> str:
    """Batch key holding the processed reference frame of ``tactile_key``."""
    return f"{tactile_key}{REFERENCE_SUFFIX}"
