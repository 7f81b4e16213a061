"""Checks of a parsed descriptor against its URDF, and pydantic errors as one line.

Every error is one line: ``<file>: <field path>: <problem>; <valid choices or expected>``.
"""

from __future__ import annotations

import difflib
import fnmatch
import typing
from pathlib import Path
from typing import Optional

import numpy as np
from pydantic import BaseModel, ValidationError

from dextele.errors import DescriptorError
from dextele.robot.schema import ARM_POINTS, SIDES, RobotDescriptor
from dextele.robot.urdf_file import UrdfInfo


def choices(value: str, options: list[str], limit: int = 12) -> str:
    """``did you mean ...? available: ...`` for a value not among ``options`` (at most ``limit`` shown)."""
    close = difflib.get_close_matches(value, options, n=3, cutoff=0.5)
    shown = ", ".join(options[:limit]) + (f", ... ({len(options) - limit} more)" if len(options) > limit else "")
    hint = f"did you mean {', '.join(map(repr, close))}? " if close else ""
    return f"{hint}available: {shown}"


def format_validation_error(file: Path, exc: ValidationError, model: type[BaseModel]) -> str:
    """The first error of a pydantic validation of ``model`` from ``file`` as one line (unknown fields first)."""
    # An unknown field is usually a typo of a missing one; report it first, it says more.
    err = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")[0]
    loc = ".".join(str(p) for p in err["loc"])
    if err["type"] == "extra_forbidden":
        parent = _model_at(model, err["loc"][:-1])
        allowed = ", ".join(parent.model_fields) if parent else ""
        return f"{file}: {loc}: unknown field; expected one of: {allowed}"
    msg = err["msg"].removeprefix("Value error, ")
    got = err.get("input")
    if err["type"] == "finite_number":
        return f"{file}: {loc}: {got!r} is not a finite number; expected a finite number"
    shown = "" if isinstance(got, (dict, list)) or got is None else f" (got {got!r})"
    return f"{file}: {loc or 'top level'}: {msg}{shown}"


def _model_at(model: type[BaseModel], loc: tuple) -> Optional[type[BaseModel]]:
    """The pydantic model class at a location path (for 'expected one of' messages), if any."""
    def unwrap(tp: object) -> object:
        while not (isinstance(tp, type) and issubclass(tp, BaseModel)):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if not args:
                return tp
            tp = args[-1]
        return tp

    current: object = model
    for part in loc:
        current = unwrap(current)
        if isinstance(current, type) and issubclass(current, BaseModel) and part in current.model_fields:
            current = current.model_fields[part].annotation
    current = unwrap(current)
    return current if isinstance(current, type) and issubclass(current, BaseModel) else None



def check_against_urdf(file: Path, d: RobotDescriptor, info: UrdfInfo) -> None:
    """Every joint, link, limit, neutral value, mimic coupling and rate-limit key of ``d`` fits the URDF.

    Raises:
        DescriptorError: the first misfit, naming ``file``, the field path, the value and the choices.
    """
    urdf_name = info.path.name
    movable = sorted(j for j in info.joints if info.movable(j))

    def fail(field: str, problem: str) -> None:
        raise DescriptorError(f"{file}: {field}: {problem}")

    def check_joint(field: str, joint: str) -> None:
        if joint not in info.joints:
            fail(field, f"{joint!r} is not a joint of {urdf_name}; {choices(joint, movable)}")
        if not info.movable(joint):
            fail(field, f"{joint!r} is a {info.joints[joint].type} joint; expected a revolute, continuous "
                        f"or prismatic one")

    def check_link(field: str, link: str) -> None:
        if link not in info.links:
            fail(field, f"{link!r} is not a link of {urdf_name}; {choices(link, info.links)}")

    seen: dict[str, str] = {}

    def claim(field: str, joint: str) -> None:
        """``joint`` exists and no other part listed it before ``field``."""
        check_joint(field, joint)
        if joint in seen:
            fail(field, f"{joint!r} is already used by {seen[joint]}; each joint belongs to one part")
        seen[joint] = field

    for side in SIDES:
        arm = d.arms[side]
        for i, joint in enumerate(arm.joints):
            claim(f"arms.{side}.joints[{i}]", joint)
        for prev, nxt in zip(arm.joints, arm.joints[1:]):
            above = info.ancestors_of_link(info.joints[nxt].parent)
            if prev not in above:
                fail(f"arms.{side}.joints", f"chain is broken between {prev!r} and {nxt!r}; expected each "
                                            f"joint to be below the previous one in {urdf_name}")
            skipped = [j for j in above[:above.index(prev)] if info.movable(j)]
            if skipped:
                fail(f"arms.{side}.joints", f"movable joint {skipped[0]!r} lies between {prev!r} and {nxt!r} "
                                            f"but is not listed; expected every movable joint of the chain")
        for point in ARM_POINTS:
            check_link(f"arms.{side}.frames.{point}", getattr(arm.frames, point))
        _check_frame_order(fail, f"arms.{side}.frames", arm.frames, info)
        wrist = arm.frames.wrist
        above_wrist = info.ancestors_of_link(wrist)
        if arm.joints[-1] not in above_wrist:
            fail(f"arms.{side}.frames.wrist", f"{wrist!r} is not below the last arm joint {arm.joints[-1]!r}; "
                                              f"expected the flange or a link attached to it")
        skipped = [j for j in above_wrist[:above_wrist.index(arm.joints[-1])] if info.movable(j)]
        if skipped:
            fail(f"arms.{side}.joints", f"movable joint {skipped[-1]!r} lies between the last listed joint "
                                        f"{arm.joints[-1]!r} and the wrist frame {wrist!r} but is not listed; "
                                        f"expected every movable joint up to the flange")

    if d.hands:
        for side in SIDES:
            hand = d.hands[side]
            flange = d.arms[side].joints[-1]
            for i, joint in enumerate(hand.joints):
                field = f"hands.{side}.joints[{i}]"
                claim(field, joint)
                if flange not in info.ancestors_of_link(info.joints[joint].child):
                    fail(field, f"{joint!r} is not below the {side} arm's flange {flange!r}; expected the {side} "
                                f"hand's joints")
            for finger, ff in hand.fingers.items():
                for key in ("base", "middle", "tip"):
                    link = getattr(ff, key)
                    check_link(f"hands.{side}.fingers.{finger}.{key}", link)
                    if flange not in info.ancestors_of_link(link):
                        fail(f"hands.{side}.fingers.{finger}.{key}",
                             f"{link!r} is not below the {side} arm's flange {flange!r}")
            for i, m in enumerate(hand.mimic or []):
                field = f"hands.{side}.mimic[{i}]"
                check_joint(f"{field}.joint", m.joint)
                if m.source not in hand.joints:
                    fail(f"{field}.source", f"{m.source!r} is not an actuated joint of the {side} hand; "
                                            f"available: {', '.join(hand.joints)}")
                if m.joint in seen:
                    fail(f"{field}.joint", f"{m.joint!r} is already used by {seen[m.joint]}")
                if flange not in info.ancestors_of_link(info.joints[m.joint].child):
                    fail(f"{field}.joint", f"{m.joint!r} is not below the {side} arm's flange {flange!r}; expected "
                                           f"a joint of the {side} hand")
                seen[m.joint] = f"{field}.joint"
        _check_mimic(fail, d, info)
        if d.hand_model is not None:
            _check_hand_model(fail, file, d, info)

    for joint, (lo, hi) in d.limits.items():
        field = f"limits.{joint}"
        if joint not in d.actuated_joints:
            fail(field, f"{joint!r} is not an actuated joint; available: {', '.join(d.actuated_joints)}")
        ulo, uhi = info.limits[joint]
        if lo < ulo - 1e-9 or hi > uhi + 1e-9:
            fail(field, f"[{lo}, {hi}] is outside the URDF's limits [{ulo}, {uhi}]; expected a range within them")
    for joint, value in d.neutral.items():
        field = f"neutral.{joint}"
        if joint not in d.actuated_joints:
            fail(field, f"{joint!r} is not an actuated joint; available: {', '.join(d.actuated_joints)}")
        lo, hi = d.limits.get(joint, info.limits[joint])
        if not lo <= value <= hi:
            source = "limits" if joint in d.limits else f"{urdf_name} limits"
            fail(field, f"{value} is outside the joint's range [{lo}, {hi}] ({source}); expected a value within it")
    for i, cap in enumerate(d.collision.capsules):
        check_link(f"collision.capsules[{i}].link", cap.link)
    _check_rate_limits(fail, d, info)


def _check_hand_model(fail, file: Path, d: RobotDescriptor, info: UrdfInfo) -> None:
    """The hand model's pre-shape lies within both hands' joint limits and its force model file exists."""
    hm = d.hand_model
    for name, value in hm.preshape.items():
        for side in SIDES:
            joint = d.hands[side].joints[hm.actuators.index(name)]
            lo, hi = d.limits.get(joint, info.limits[joint])
            if not lo <= value <= hi:
                fail(f"hand_model.preshape.{name}", f"{value} is outside the range [{lo}, {hi}] of {joint!r}; "
                                                    f"expected a value within it")
    if hm.force_model is not None and not (file.parent / hm.force_model).is_file():
        fail("hand_model.force_model", f"{hm.force_model!r} does not exist; expected a file written by "
                                       f"'dextele grasp fit', relative to {file.parent}")


#: how far a mimic joint driven over its source's whole range may pass its own URDF limits, as a fraction of
#: the mimic joint's range (covers URDF numbers rounded to a few digits)
MIMIC_RANGE_TOLERANCE = 1e-3


def _check_mimic(fail, d: RobotDescriptor, info: UrdfInfo) -> None:
    """Each effective mimic coupling leads (possibly through other mimics, without a cycle) to an actuated
    joint, and maps that joint's range into the mimic joint's URDF limits (within
    :data:`MIMIC_RANGE_TOLERANCE` of that range)."""
    urdf_name = info.path.name
    actuated = set(d.actuated_joints)
    mimic = {m.joint: m for m in info.effective_mimic(d)}
    for m in mimic.values():
        explicit = m.joint not in info.urdf_mimic or info.urdf_mimic[m.joint] != m
        what = f"mimic joint {m.joint!r}" if explicit else f"URDF mimic joint {m.joint!r}"
        above = info.ancestors_of_link(info.joints[m.joint].child)
        field = "hands." + next(side for side in SIDES if d.arms[side].joints[-1] in above)
        field += ".mimic" if explicit else ""
        if m.joint in actuated:
            fail(field, f"{what} is also listed as an actuated hand joint; expected it either actuated or "
                          f"following {m.source!r}, not both")
        chain, source, gain, offset = [m.joint], m.source, m.multiplier, m.offset
        while source in mimic and source not in actuated:
            if source in chain:
                fail(field, f"{what} is part of a mimic cycle {' -> '.join(chain + [source])}; expected each "
                              f"chain of mimics to end at an actuated joint")
            chain.append(source)
            gain, offset = gain * mimic[source].multiplier, gain * mimic[source].offset + offset
            source = mimic[source].source
        if source not in info.joints:
            movable = sorted(j for j in info.joints if info.movable(j))
            fail(field, f"{what} follows {source!r}, which is not a joint of {urdf_name}; "
                          f"{choices(source, movable)}; expected its <mimic joint> to name an existing joint, "
                          f"or an explicit hands.*.mimic list")
        if source not in actuated:
            fail(field, f"{what} follows {source!r}, which is not actuated; list {source!r} under "
                          f"hands.*.joints or give an explicit mimic list")
        if info.joints[m.joint].type == "continuous":
            continue
        lo, hi = d.limits.get(source, info.limits[source])
        reach = sorted((gain * lo + offset, gain * hi + offset))
        mlo, mhi = info.limits[m.joint]
        tolerance = MIMIC_RANGE_TOLERANCE * (mhi - mlo)
        if reach[0] < mlo - tolerance or reach[1] > mhi + tolerance:
            fail(field, f"{what} = {gain:g} * {source!r} + {offset:g} reaches [{reach[0]:.6g}, {reach[1]:.6g}] "
                          f"over the range [{lo:g}, {hi:g}] of {source!r}, outside its own limits [{mlo:g}, {mhi:g}] in "
                          f"{urdf_name}; expected a coupling that stays within them (or tighter limits for "
                          f"{source!r})")


def check_root_frame(file: Path, robot) -> None:
    """At the neutral pose the left arm's shoulder frame is on +y of the right arm's (REP-103: x forward,
    y left, z up, the frame the human motion is mapped into).

    A URDF whose root is turned (y forward, say), or arms given the wrong sides, validates joint by joint,
    but the person is then mapped mirrored or rotated onto it and retargeting is poor with no error. Only
    what is certain is checked: the left-minus-right shoulder offset must have a positive y, more than 1 %
    of the shoulders' distance (so that float noise on shoulders side by side along x does not pass).

    Raises:
        DescriptorError: naming ``file``, both shoulder frames and their positions.
    """
    d, info = robot.descriptor, robot.urdf_info
    q = dict(zip(d.actuated_joints, robot.neutral))
    left, right = (info.link_pose(d.arms[side].frames.shoulder, q)[:3, 3] for side in SIDES)
    if left[1] - right[1] > 0.01 * np.linalg.norm(left - right):
        return
    at = lambda p: "(" + ", ".join(f"{round(v, 3) + 0.0:.3f}" for v in p) + ")"  # noqa: E731  (+ 0.0: no -0.000)
    raise DescriptorError(
        f"{file}: arms.left.frames.shoulder: {d.arms['left'].frames.shoulder!r} is at {at(left)} m and the right "
        f"arm's shoulder {d.arms['right'].frames.shoulder!r} at {at(right)} m at the neutral pose, in the root "
        f"frame of {info.path.name}; expected the left shoulder at larger y than the "
        f"right: the root frame should follow REP-103, x forward, y left, z up")


def _check_frame_order(fail, field: str, frames, info: UrdfInfo) -> None:
    """The elbow frame is strictly above the wrist frame in the URDF's tree, the shoulder strictly above the
    elbow. Swapped or misplaced frames validate link by link, yet the human arm is then mapped onto a
    folded or inverted robot arm (and a shared link gives a segment of length zero); the upper point is
    blamed, since the wrist is checked against the arm chain on its own."""
    urdf_name = info.path.name
    for upper, lower in (("elbow", "wrist"), ("shoulder", "elbow")):
        a, b = getattr(frames, upper), getattr(frames, lower)
        if a in info.links_above(b):
            continue
        if a == b:
            got = f"{a!r} is also the {lower} frame"
        elif b in info.links_above(a):
            got = f"{a!r} is below the {lower} frame {b!r} in {urdf_name}"
        else:
            got = f"{a!r} is not above the {lower} frame {b!r} in {urdf_name} (another branch)"
        fail(f"{field}.{upper}", f"{got}; expected a link above it (the shoulder, elbow and wrist frames in "
                                 f"this order down the arm's chain)")


def _check_rate_limits(fail, d: RobotDescriptor, info: UrdfInfo) -> None:
    """``max_velocity`` / ``max_acceleration`` keys name actuated or mimic joints, or patterns matching one."""
    movable = d.actuated_joints + [m.joint for m in info.effective_mimic(d)]
    for key in ("max_velocity", "max_acceleration"):
        for name in getattr(d, key).joints:
            if name in movable or any(fnmatch.fnmatchcase(j, name) for j in movable):
                continue
            fail(f"{key}.joints.{name}", f"{name!r} matches no actuated or mimic joint; expected one of their "
                                         f"names or a pattern matching one; {choices(name, movable)}")
