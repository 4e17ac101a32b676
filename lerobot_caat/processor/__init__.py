"""CAAT processor steps (registered with LeRobot's ``ProcessorStepRegistry`` on import)."""

from lerobot_caat.processor.tactile_processor import (
    CAATTactileProcessorStep,
    make_caat_pre_post_processors,
    make_tactile_processor_step,
)

__all__ = ["CAATTactileProcessorStep", "make_caat_pre_post_processors", "make_tactile_processor_step"]
