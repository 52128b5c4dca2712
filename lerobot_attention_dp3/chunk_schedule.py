"""Which rollout observations the policy reads, as the policy tells the preprocessor.

LeRobot's rollout runs the preprocessor on every control tick and then the policy, and nothing links the
two. The segmentation step needs to know which ticks' observations the policy will read, because a
segmenter costs more than the policy on a CPU and runs only on those ticks. The policy knows: with
action queues it reads the tick that samples a chunk and the ``n_obs_steps - 1`` ticks before, whatever
``--policy.n_action_steps`` the rollout gave it, and under real-time chunking it reads every
preprocessed observation, one per chunk, ``inference_delay`` control ticks apart.

The policy publishes that after each call in the :class:`ChunkSchedule` of its camera; the rollout steps
of the preprocessor read it on the next tick (and tell the policy whether the arm holds on this one).
One process rolls out one policy per camera name, as ``lerobot-rollout`` and ``attention-dp3-rollout``
do; a policy's ``reset`` clears its schedule, and until the policy has said anything the steps fall back
to the checkpoint's saved cadence.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ChunkSchedule:
    """What the policy said after its last call.

    ``next_read``: whether the policy reads the next preprocessed observation (``None``: no call since
    ``reset``). ``ticks_per_call``: control ticks between two preprocessor calls (1 with action queues,
    the inference delay under real-time chunking), so that fault bounds in seconds stay seconds.
    ``holding``: the other way, written by the preprocessor's observation step on every rollout tick:
    whether the pipeline's safety steps hold the arm on this tick (a perception fault, a lost or frozen
    frame, a non-finite state). A chunk planned before or during a hold was planned for where the arm
    no longer is, or from an observation that failed, so the policy drops the rest of it on the first
    tick after the hold and plans again; under real-time chunking, where the arm held through a whole
    chunk, the next chunk does not follow that chunk's leftover actions.
    """

    next_read: bool | None = None
    ticks_per_call: int = 1
    holding: bool = False

    def reset(self) -> None:
        self.next_read, self.ticks_per_call, self.holding = None, 1, False


_SCHEDULES: dict[str, ChunkSchedule] = {}


def chunk_schedule(camera: str) -> ChunkSchedule:
    """The process's schedule for the policy that reads camera ``camera`` (created on first use)."""
    return _SCHEDULES.setdefault(camera, ChunkSchedule())
