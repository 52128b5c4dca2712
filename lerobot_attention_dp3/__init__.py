"""Attention-DP3 and DP3 as a LeRobot policy plugin.

Importing the package registers the ``dp3`` and ``attention_dp3`` policy types and the processor steps
with LeRobot (the LeRobot CLIs import it through the ``lerobot_policy_attention_dp3`` module), and
changes nothing else: how a training dataset is read changes only when one of these policies trains
(:func:`.point_cloud_cache.prepare_training_datasets`).
"""

from .configuration_attention_dp3 import AttentionDP3Config, DP3Config
from .modeling_attention_dp3 import AttentionDP3Policy, DP3Policy
from .perception.calibration import CalibrationError, CameraCalibration
from .processor_attention_dp3 import (
    AttentionDP3ObservationProcessorStep,
    make_attention_dp3_pre_post_processors,
    make_dp3_pre_post_processors,
)
from .safety_steps import AttentionDP3ActionSafetyStep, AttentionDP3ObservationGuardStep

__all__ = [
    "AttentionDP3ActionSafetyStep",
    "AttentionDP3Config",
    "AttentionDP3ObservationGuardStep",
    "AttentionDP3ObservationProcessorStep",
    "AttentionDP3Policy",
    "CalibrationError",
    "CameraCalibration",
    "DP3Config",
    "DP3Policy",
    "make_attention_dp3_pre_post_processors",
    "make_dp3_pre_post_processors",
]
