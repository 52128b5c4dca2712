"""LeRobot discovers plugins by distribution name; this module only imports the real package."""
import lerobot_attention_dp3  # noqa: F401
