"""Names shared by the CAAT processor step and the policies."""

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

# Modality groups of the partitioned readout, in the order their gammas are stacked.
GROUP_PROPRIO, GROUP_CAMERA, GROUP_TACTILE = 0, 1, 2


def reference_key(tactile_key: str) -> str:
    """Batch key holding the processed reference frame of ``tactile_key``."""
    return f"{tactile_key}{REFERENCE_SUFFIX}"
