"""Attention-DP3 and DP3 as a LeRobot policy plugin.

Importing the package registers the ``attention_dp3`` and ``dp3`` policy types and the preprocessor
step with LeRobot (the LeRobot CLIs import it through the ``lerobot_policy_attention_dp3`` module), and
applies the dataset backport of :mod:`.lerobot_backports` where the installed LeRobot needs it.
"""

from .configuration_attention_dp3 import AttentionDP3Config, DP3Config
from .lerobot_backports import apply_dataset_query_backport
from .modeling_attention_dp3 import AttentionDP3Policy, DP3Policy
from .perception.calibration import CalibrationError, CameraCalibration
from .processor_attention_dp3 import (
    AttentionDP3ObservationProcessorStep,
    make_attention_dp3_pre_post_processors,
    make_dp3_pre_post_processors,
)
from .safety_steps import AttentionDP3ActionSafetyStep, AttentionDP3ObservationGuardStep

apply_dataset_query_backport()  # LeRobot 0.6.1's delta queries decode unused images; see lerobot_backports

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
