"""Joint names of common mocap rigs: which side a joint is on and which body part it names.

A name is reduced to a side (``"L"``, ``"R"`` or ``None``) and a lower-case base word:
``mixamorig:LeftForeArm`` -> (L, "forearm"), ``UpperArm_L`` -> (L, "upperarm"),
``DEF-thigh.L`` -> (L, "thigh"), ``J_Bip_R_LowerLeg`` -> (R, "lowerleg"),
``Bip01 L Calf`` -> (L, "calf"), ``lfemur`` -> (L, "femur"), ``spine.001`` -> (None, "spine001").
:data:`LIMB_WORDS` lists the base words each rig uses for each limb joint; the matching in
:mod:`tracker_daemon.motion.humanoid` reads them in the order of the limb, so a word that two
rigs use for different joints (CMU's 3ds Max release calls the upper arm ``LeftShoulder``
after a ``LeftCollar``) still lands on the right joint.

Rigs covered: Bandai Namco, CMU (MotionBuilder-friendly, 3ds Max-friendly and the original
ASF names), Mixamo, LAFAN1/Ubisoft, Rokoko, Unity/VRM (and VRoid's ``J_Bip_*``), Blender
Rigify, 3ds Max Biped, Unreal, MotionBuilder HumanIK, Biovision, OptiTrack Motive (``LUArm``: the side
glued on as a capital), DAZ Genesis (``lShldrBend``, ``lShldrTwist``: a Bend/Twist/Roll suffix is dropped).
"""
from __future__ import annotations

import re
from functools import lru_cache

# Base words per canonical limb joint (side removed), any rig. "shoulder" names the
# clavicle in most rigs and the upper arm in CMU's 3ds Max release (after "collar"); "hip"
# with a side is CMU's 3ds Max upper leg (the pelvis itself has no side).
LIMB_WORDS: dict[str, tuple[str, ...]] = {
    "Shoulder": ("shoulder", "collar", "clavicle", "clav", "collarbone"),
    "UpperArm": ("upperarm", "arm", "uparm", "humerus", "shoulder", "uarm", "shldr"),
    "LowerArm": ("lowerarm", "forearm", "lowarm", "elbow", "radius", "farm"),
    "Hand": ("hand", "wrist"),
    "UpperLeg": ("upperleg", "upleg", "thigh", "femur", "hip", "legupper"),
    "LowerLeg": ("lowerleg", "leg", "lowleg", "shin", "calf", "knee", "tibia", "leglower"),
    "Foot": ("foot", "ankle"),
    "Toes": ("toes", "toe", "toebase", "ball", "toe0", "toes0", "toebase0"),
}
# Side-less words for the head (Rigify's deform head is spine.006). The pelvis, spine,
# chest and neck are found from the hierarchy, not by name (rigs disagree most there).
HEAD_WORDS: tuple[str, ...] = ("head", "spine006")

# What a user may call a rig's joints, for the error messages.
EXAMPLES: dict[str, str] = {
    "Hand": "LeftHand, Hand_L, hand.L, LeftWrist, lwrist",
    "Foot": "LeftFoot, Foot_L, foot.L, LeftAnkle, lfoot",
    "Head": "Head, head, J_Bip_C_Head",
}

# Prefixes that carry no meaning: namespaces are cut at ':' or '|' first.
_PREFIX = re.compile(r"^(def-|org-|mch-|j_bip_|bip0*1[ _]?|bip00[0-9][ _]?|mixamorig[0-9]*[_:]?|cc_base_|"
                     r"character[0-9]*_)", re.IGNORECASE)
_TOKEN = re.compile(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|[0-9]+")
_SIDE = {"left": "L", "l": "L", "right": "R", "r": "R"}
_CENTRE = {"c", "center", "centre", "mid", "m"}
# OptiTrack Motive glues a capital side onto a capital word: LThigh, RHand, and its two-capital UArm
# and FArm. Only a single L/R before a capitalised word (LEFTArm is the word LEFT, LUMBAR no side).
_GLUED_SIDE = re.compile(r"^([LR])(?=[A-Z][a-z]|[UF]Arm)")
# DAZ Genesis splits a limb segment into two joints: lShldrBend, lShldrTwist (one segment, "shldr").
SEGMENT_PARTS = {"bend", "twist", "roll"}
# CMU's ASF names glue the side on: lfemur, rhumerus, lhipjoint.
_ASF = {"hipjoint", "femur", "tibia", "foot", "toes", "clavicle", "humerus", "radius", "wrist", "hand",
        "fingers", "thumb"}


@lru_cache(maxsize=4096)
def side_and_base(name: str) -> tuple[str | None, str]:
    """``(side, base)`` of a joint name; see the module docstring."""
    s = re.split(r"[:|]", name)[-1]
    s = _PREFIX.sub("", s, count=1)
    glued = _GLUED_SIDE.match(s)
    tokens = _TOKEN.findall(s[1:] if glued else s)
    side = glued.group(1) if glued else None
    rest = []
    for t in tokens:
        low = t.lower()
        if side is None and low in _SIDE:
            side = _SIDE[low]
        elif low not in _CENTRE or len(tokens) == 1:
            rest.append(low)
    if len(rest) > 1 and rest[-1] in SEGMENT_PARTS:
        rest.pop()
    base = "".join(rest)
    if side is None and len(base) > 1 and base[0] in "lr" and base[1:] in _ASF:
        side, base = base[0].upper(), base[1:]
    return side, base


def is_segment_part(name: str) -> bool:
    """Whether ``name`` ends in Bend/Twist/Roll (one of a limb segment's joints)."""
    toks = _TOKEN.findall(re.split(r"[:|]", name)[-1])
    return len(toks) > 1 and toks[-1].lower() in SEGMENT_PARTS


def is_limb_word(name: str, role: str, side: str) -> bool:
    """Whether ``name`` names the ``role`` joint (``"UpperArm"``, ...) of ``side``."""
    s, base = side_and_base(name)
    return s == side and base in LIMB_WORDS[role]


def is_head(name: str) -> bool:
    s, base = side_and_base(name)
    return s is None and base in HEAD_WORDS
