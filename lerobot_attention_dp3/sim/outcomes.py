"""Why an evaluation episode failed: a per-episode trace of the grasp and its classification.

:class:`EpisodeTrace` records, after every control step, what the simulator knows and the policy does
not: how close the grasp point came to the cube, how high the cube rose, whether it was held, how far
the jaw closed, and how far the cube and the distractors were moved. :func:`classify` turns a finished
trace into one outcome class (:data:`OUTCOMES`):

==========================  ===================================================================
``success``                 the cube was lifted more than 0.10 m and held (the environment's test)
``collided_with_distractor`` a distractor was moved more than :data:`DISTRACTOR_MOVED_M`
``stalled_above_cube``      the grasp point came within :data:`ABOVE_XY_M` of the cube horizontally but
                            never descended to within :data:`REACH_M` of its centre
``never_reached``           the grasp point never came within :data:`REACH_M` of the cube's centre, nor
                            above it
``pushed_cube``             the cube slid more than :data:`PUSHED_M` on the table before any grasp
``closed_on_nothing``       the jaw closed fully (opening below :data:`EMPTY_JAW_OPENING`) with no
                            cube in it
``grasped_and_dropped``     the cube was held above :data:`GRASP_LIFT_M` at some step, then lost
``lifted_too_little``       the cube is held at the end but below the success height
``timed_out``               reached the cube, never closed on it nor lost it: the episode ran out
==========================  ===================================================================

The first matching class in this order wins. Distances are metres in the robot base frame; the jaw
opening is the state's gripper value (0 = closed limit, 100 = open; about 30 around the cube).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

OUTCOMES = (
    "success",
    "collided_with_distractor",
    "stalled_above_cube",
    "never_reached",
    "pushed_cube",
    "closed_on_nothing",
    "grasped_and_dropped",
    "lifted_too_little",
    "timed_out",
)
REACH_M = 0.03
ABOVE_XY_M = 0.02
PUSHED_M = 0.03
GRASP_LIFT_M = 0.02
DISTRACTOR_MOVED_M = 0.02
EMPTY_JAW_OPENING = 10.0
OPEN_JAW_OPENING = 50.0


@dataclass
class EpisodeTrace:
    """Running per-episode measurements (call :meth:`start` after reset, :meth:`update` after each step).

    Attributes:
        min_reach_m: closest approach of the grasp point to the cube's centre.
        min_xy_m: closest horizontal approach of the grasp point to the cube's centre.
        max_lift_m: highest the cube rose above its initial height.
        max_held_lift_m: highest lift while the cube was held at the gripper.
        min_jaw_opening: smallest jaw opening (state units, 0..100) after the jaw first opened past
            :data:`OPEN_JAW_OPENING` (the home pose starts closed).
        cube_slide_m: largest horizontal displacement of the cube while it was not lifted.
        max_distractor_moved_m: largest displacement of any distractor from its initial place.
        held_at_end, lift_at_end_m, jaw_at_end: the final step's values.
        success: the environment's success flag at the end.
    """

    min_reach_m: float = float("inf")
    min_xy_m: float = float("inf")
    max_lift_m: float = 0.0
    max_held_lift_m: float = 0.0
    min_jaw_opening: float = 100.0
    cube_slide_m: float = 0.0
    max_distractor_moved_m: float = 0.0
    held_at_end: bool = False
    lift_at_end_m: float = 0.0
    jaw_at_end: float = 100.0
    success: bool = False

    def start(self, env) -> None:
        """Remember the initial cube and distractor positions of ``env`` (a reset ``SO101ClutterPickEnv``)."""
        self._cube0 = env.target_position[:2].copy()
        self._distractors0 = env.distractor_positions()
        self._opened = False
        self.update(env, success=False)

    def update(self, env, success: bool) -> None:
        """Fold in ``env``'s state after one control step."""
        cube = env.target_position
        lift = env.cube_lift()
        held = env.cube_held()
        jaw = float(env.state()[5])
        grasp = env.ik_point_pos
        self.min_reach_m = min(self.min_reach_m, float(np.linalg.norm(grasp - cube)))
        self.min_xy_m = min(self.min_xy_m, float(np.linalg.norm(grasp[:2] - cube[:2])))
        self.max_lift_m = max(self.max_lift_m, lift)
        if held:
            self.max_held_lift_m = max(self.max_held_lift_m, lift)
        self._opened = self._opened or jaw > OPEN_JAW_OPENING
        if self._opened:
            self.min_jaw_opening = min(self.min_jaw_opening, jaw)
        if lift < GRASP_LIFT_M and self.max_held_lift_m < GRASP_LIFT_M:
            self.cube_slide_m = max(self.cube_slide_m, float(np.linalg.norm(cube[:2] - self._cube0)))
        if len(self._distractors0):
            moved = np.linalg.norm(env.distractor_positions() - self._distractors0, axis=1).max()
            self.max_distractor_moved_m = max(self.max_distractor_moved_m, float(moved))
        self.held_at_end, self.lift_at_end_m, self.jaw_at_end = held, lift, jaw
        self.success = bool(success)

    def to_dict(self) -> dict[str, float | bool]:
        """The measurements as JSON-ready values (metres rounded to 0.01 mm)."""
        return {k: (round(v, 5) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def classify(trace: EpisodeTrace) -> str:
    """The outcome class of a finished episode (see the module docstring for the rules and their order)."""
    if trace.success:
        return "success"
    if trace.max_distractor_moved_m > DISTRACTOR_MOVED_M:
        return "collided_with_distractor"
    if trace.min_reach_m > REACH_M:
        return "stalled_above_cube" if trace.min_xy_m < ABOVE_XY_M else "never_reached"
    if trace.cube_slide_m > PUSHED_M and trace.max_held_lift_m < GRASP_LIFT_M:
        return "pushed_cube"
    if trace.min_jaw_opening < EMPTY_JAW_OPENING and trace.max_held_lift_m < GRASP_LIFT_M:
        return "closed_on_nothing"
    if trace.max_held_lift_m >= GRASP_LIFT_M and not trace.held_at_end:
        return "grasped_and_dropped"
    if trace.held_at_end and trace.lift_at_end_m > GRASP_LIFT_M:
        return "lifted_too_little"
    return "timed_out"


def outcome_counts(outcomes: list[str]) -> dict[str, int]:
    """Episodes per outcome class, every class present (zeros included), in :data:`OUTCOMES` order."""
    unknown = sorted(set(outcomes) - set(OUTCOMES))
    if unknown:
        raise ValueError(f"unknown outcome classes {unknown}: use those of OUTCOMES {OUTCOMES}.")
    return {name: outcomes.count(name) for name in OUTCOMES}
