"""Is a motion the motion test found seen by the frame, or by one tube?

:func:`zframe.consistency.detect_motion` calls two groups of slices that want
different poses a move, robust to a few biased sections (a delete-one-centre
jackknife). A rigid frame that moves displaces **every** tube; a tube whose fill ends
partway (air along the top of a tilted tube, a fluid level), or that holds a long
bubble, biases its own sections on one side of that point only, and in a clinical-look
scan that is a run of consecutive slices: the same signature as a move, made by one
tube. The delete-one-centre jackknife cannot see it (it is many centres), so on still
frames of that kind the test fired (issue 23: a still frame called moved, "slices 1-2
and 3-9 want poses 0.76 mm / 0.68 deg apart").

Here a found move is confirmed by leaving out each tube in turn, then each pair of
tubes (:data:`MAX_LEFT_OUT`): if, without their centres, the slices are tested and no
split is even significant, **and** the remaining centres still decide every pose parameter of each group
with three or more centres (:func:`zframe.support.pose_support`; so a move of the frame,
whatever its direction, would show in them), the move is those tubes', not the frame's,
and is not taken as motion (a warning names the tubes and the slices). Otherwise it
stands. A real move of the frame displaces every tube, so it survives leaving one or two
out: the never-wrong property's moved frames (``tests/test_never_wrong.py``) and
``tests/test_trust.py`` check that recall.
"""

from __future__ import annotations

import dataclasses
from itertools import combinations

import numpy as np

from .consistency import ConsistencyParams, MotionTest, detect_motion
from .geometry import FrameModel
from .observations import Observations
from .transform import RigidTransform

__all__ = ["MAX_LEFT_OUT", "confirm_motion"]

#: Up to how many tubes are left out together: a partial fill can end in two tubes at
#: once (a fluid level crosses every tube that runs through it); a move of the frame
#: still shows in the five or more others of a seven-tube frame.
MAX_LEFT_OUT = 2


def _span(idx) -> str:
    idx = sorted(idx)
    return f"{idx[0]}" if len(idx) == 1 else f"{idx[0]}-{idx[-1]}"


def confirm_motion(frame: FrameModel, obs: Observations, pose: RigidTransform, motion: MotionTest,
                   params: ConsistencyParams = ConsistencyParams()) -> tuple[MotionTest, str]:
    """Keep a found move only if every tube shows it.

    Parameters
    ----------
    frame : FrameModel
    obs : Observations
        The centres the pose was fitted to (inliers only, LPS mm).
    pose : RigidTransform
        The common fit (frame -> LPS, mm).
    motion : MotionTest
        :func:`~zframe.consistency.detect_motion`'s result on the same centres.
    params : ConsistencyParams

    Returns
    -------
    (MotionTest, str)
        ``motion`` unchanged with "" when it is not a move or every tube shows it; the
        same test with ``moved`` False and a warning naming the tubes it rests on when
        those tubes alone make it; ``motion`` unchanged with a warning naming them as a
        possible cause when leaving them out clears it but leaves some pose parameter
        undecided (the move is then kept: it may be one).
    """
    if not motion.moved:
        return motion, ""
    tubes = np.asarray(obs.tube)
    present = [int(t) for t in np.unique(tubes)]
    hint = ""
    if motion.kind == "drift":
        # (a drift's retests skip its leave-one-slice-out check: harder to clear, never easier)
        params = dataclasses.replace(params, shift_each_slice_out=False)
    for size in range(1, MAX_LEFT_OUT + 1):
        for left_out in combinations(present, size):
            rest = obs.select(~np.isin(tubes, left_out))
            again = detect_motion(frame, rest, pose, params)
            if again.split_after is None or again.moved or again.p_value < again.threshold_p:
                # Untestable without them, still a move, or still a significant split (a
                # split the robustness criteria let pass is no evidence against a move).
                continue
            names = ", ".join(frame.tubes[t].name for t in left_out)
            if not _sees_every_parameter(frame, rest, pose, motion):
                # Without them the groups cannot show every kind of move: it may be one.
                hint = hint or (
                    f"slices {_span(motion.first_group)} and {_span(motion.second_group)} want different poses; "
                    f"without {'tube' if size == 1 else 'tubes'} {names}'s centres no move is found, but the "
                    "other tubes alone do not decide every pose parameter, so it may be motion: if the frame "
                    f"was still, check that {names} {'is' if size == 1 else 'are'} filled (a fill that ends "
                    "there, a fluid level or air along it) and scan more slices through the diagonal tubes")
                continue
            whose = f"tube {names}'s" if size == 1 else f"tubes {names}'"
            note = (f"slices {_span(motion.first_group)} and {_span(motion.second_group)} want poses "
                    f"{motion.effect_mm:.2f} mm / {motion.effect_deg:.2f} deg apart only through {whose} "
                    f"centres (without them no move is found, and the other tubes decide every pose "
                    f"parameter in both groups): a partial fill, a fluid level or air along "
                    f"{'that tube' if size == 1 else 'those tubes'}, not motion of the frame; check that "
                    f"{names} {'is' if size == 1 else 'are'} filled")
            return dataclasses.replace(motion, moved=False), note
    return motion, hint


def _sees_every_parameter(frame: FrameModel, obs: Observations, pose: RigidTransform, motion: MotionTest) -> bool:
    """Do both groups of slices, on these centres alone, decide every frame-axis pose
    parameter with :data:`zframe.support.MIN_CENTRES` or more centres? (Then a move of
    the frame, which changes some parameter, would show in them.)"""
    from .support import MIN_CENTRES, pose_support

    for group in (motion.first_group, motion.second_group):
        sub = obs.select(np.isin(obs.slice_index, list(group)))
        if len(sub) < 4:
            return False
        support = pose_support(frame, sub, pose)
        if any(p.centres < MIN_CENTRES for p in support.parameters):
            return False
    return True
