"""Find the canonical skeleton's 21 joints in any humanoid BVH hierarchy.

The limbs are found by name (:mod:`tracker_daemon.motion.names`: each side's hand, forearm,
upper arm, clavicle, foot, shin, thigh and toes), the trunk from the hierarchy, where rigs
differ most: the **hips** are the joint where the two legs meet, the **chest** where the two
arms meet, the **head** is named so; the **spine** is the first joint above the hips on the
way to the chest, the **neck** the first above the chest on the way to the head. Joints in
between (a rig's extra spine and neck joints, twist joints, CMU's hip joints) are skipped
and folded into their neighbours by the retargeting. A canonical joint that the rig lacks
(no spine joint, no neck, no clavicles, no toe joint but a foot End Site) becomes a point
fixed in its parent's frame, so every world position stays exact.

A joint map may name any canonical joint's source; the rest is found as above.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracker_daemon.kinematics.skeleton import JOINT_INDEX, JOINT_NAMES
from tracker_daemon.motion.bvh import BVHMotion
from tracker_daemon.motion.names import EXAMPLES, is_head, is_limb_word, is_segment_part, side_and_base

SIDE_WORD = {"L": "left", "R": "right"}


class SkeletonError(ValueError):
    """The file's skeleton is not a humanoid the canonical one can be found in; one line."""


@dataclass
class HumanoidMatch:
    """Where each canonical joint is in the source: source joint ``source[j]`` and the point
    ``attach[j]`` (file units, in that joint's frame; zero for a joint of the rig itself)."""

    source: np.ndarray  # (21,) int
    attach: np.ndarray  # (21, 3)
    virtual: tuple[str, ...] = ()  # canonical joints the rig lacks (points on a parent bone)

    def describe(self, motion: BVHMotion, j: int) -> str:
        own = motion.names[self.source[j]]
        return f"a point on {own}" if JOINT_NAMES[j] in self.virtual else own


def rest_offsets(motion: BVHMotion) -> np.ndarray:
    """Each joint's offset in its parent's frame in the zero pose; a joint with position
    channels takes its first frame's (some exporters keep OFFSET at zero and animate it)."""
    off = motion.offsets.copy()
    moved = [j for j, ch in enumerate(motion.channels) if any(c.lower().endswith("position") for c in ch)]
    off[moved] = motion.positions[0, moved]
    off[motion.parents < 0] = 0.0
    return off


def match_humanoid(motion: BVHMotion, given: dict[str, str] | None = None, map_source: str = "") -> HumanoidMatch:
    """The canonical joints in ``motion``; ``given``: canonical name -> source name (a joint map)."""
    return _Matcher(motion, given or {}, map_source).run()


class _Matcher:
    def __init__(self, motion: BVHMotion, given: dict[str, str], map_source: str) -> None:
        self.m = motion
        self.src = motion.source or "BVH"
        self.given = given
        self.map_source = map_source
        self.parents = motion.parents
        self.J = len(motion.names)
        self.depth = np.zeros(self.J, dtype=int)
        for j, p in enumerate(self.parents):
            self.depth[j] = self.depth[p] + 1 if p >= 0 else 0
        self.children: list[list[int]] = [[] for _ in range(self.J)]
        for j, p in enumerate(self.parents):
            if p >= 0:
                self.children[p].append(j)
        self.off = rest_offsets(motion)
        self.tiny = 1e-4 * float(np.linalg.norm(self.off, axis=1).max() or 1.0)
        self.source = np.full(len(JOINT_NAMES), -1)
        self.attach = np.zeros((len(JOINT_NAMES), 3))
        self.virtual: list[str] = []

    # ------------------------------------------------------------------ helpers
    def fail(self, what: str) -> SkeletonError:
        return SkeletonError(f"{self.src}: not a humanoid: {what}")

    def pick(self, canon: str) -> int | None:
        name = self.given.get(canon)
        if name is None:
            return None
        try:
            return self.m.names.index(name)
        except ValueError:
            raise SkeletonError(f"{self.map_source or 'joint map'}: {canon} is {name!r}, "
                                f"and {self.src} has no joint named {name!r}") from None

    def ancestors(self, j: int) -> list[int]:
        out = []
        while self.parents[j] >= 0:
            j = int(self.parents[j])
            out.append(j)
        return out

    def is_below(self, a: int, b: int) -> bool:
        """b is a strict descendant of a."""
        return a in self.ancestors(b)

    def lca(self, a: int, b: int) -> int:
        up_a = [a] + self.ancestors(a)
        for k in [b] + self.ancestors(b):
            if k in up_a:
                return k
        return -1

    def path(self, a: int, b: int) -> list[int]:
        """Joints after ``a`` down to ``b`` (inclusive), ``a`` an ancestor of ``b``."""
        out = [b]
        while self.parents[out[-1]] != a:
            out.append(int(self.parents[out[-1]]))
        return out[::-1]

    def shallowest(self, pred, under: int | None = None, exclude: set[int] = frozenset()) -> int | None:
        hits = [j for j in range(self.J) if j not in exclude and pred(self.m.names[j])
                and (under is None or self.is_below(under, j))]
        return min(hits, key=lambda j: (self.depth[j], j)) if hits else None

    def still_and_colocated(self, k: int) -> bool:
        return bool(np.linalg.norm(self.off[k]) <= self.tiny and np.ptp(self.m.rotations[:, k], axis=0).max() < 1e-6)

    def set(self, canon: str, k: int) -> None:
        self.source[JOINT_INDEX[canon]] = k

    def set_virtual(self, canon: str, parent: int, towards: list[int]) -> None:
        """``canon`` halfway from source joint ``parent`` to the end of ``towards`` (its path)."""
        self.source[JOINT_INDEX[canon]] = parent
        self.attach[JOINT_INDEX[canon]] = 0.5 * self.off[towards].sum(axis=0)
        self.virtual.append(canon)

    # ------------------------------------------------------------------ the match
    def run(self) -> HumanoidMatch:
        roots = [self.m.names[r] for r in np.flatnonzero(self.parents < 0)]
        if len(roots) > 1:
            raise SkeletonError(f"{self.src}: {len(roots)} skeletons in one file (roots {', '.join(roots)}); "
                                "a humanoid BVH has one")
        ends = {}
        for part, role in (("foot", "Foot"), ("hand", "Hand")):
            for side in ("L", "R"):
                canon = ("Left" if side == "L" else "Right") + role
                k = self.pick(canon)
                if k is None:
                    k = self.shallowest(lambda n, r=role, s=side: is_limb_word(n, r, s))
                if k is None:
                    raise self.fail(f"no {SIDE_WORD[side]} {part} (no joint named like {EXAMPLES[role]}"
                                    f"{'' if side == 'L' else ', with Right/R/_R'})")
                ends[canon] = k
        hips = self.pick("Hips")
        if hips is None:
            hips = self.lca(ends["LeftFoot"], ends["RightFoot"])
        if hips in (ends["LeftFoot"], ends["RightFoot"]) or hips < 0:
            raise self.fail(f"the feet {self.m.names[ends['LeftFoot']]} and {self.m.names[ends['RightFoot']]} "
                            "are not on two legs")
        chest = self.pick("Chest")
        if chest is None:
            chest = self.lca(ends["LeftHand"], ends["RightHand"])
        if chest in (ends["LeftHand"], ends["RightHand"]) or chest < 0:
            raise self.fail(f"the hands {self.m.names[ends['LeftHand']]} and {self.m.names[ends['RightHand']]} "
                            "are not on two arms")
        if self.given.get("Hips") is None and not self.is_below(hips, chest) and self.lca(hips, chest) not in (hips, chest, -1):
            # DAZ Genesis: the legs hang from a pelvis beside the spine, both under the hip.
            hips = self.lca(hips, chest)
        if not self.is_below(hips, chest):
            raise self.fail(f"the arms (from {self.m.names[chest]}) are not above the hips "
                            f"({self.m.names[hips]}, where the legs meet)")
        self.set("Hips", hips)
        self.set("Chest", chest)
        arms = {k for side in ("Left", "Right") for k in self.path(chest, ends[side + "Hand"])}
        head = self.pick("Head")
        if head is None:
            head = self.shallowest(is_head, under=chest, exclude=arms)
        if head is None or not self.is_below(chest, head):
            raise self.fail(f"no head above the chest {self.m.names[chest]} (no joint named like {EXAMPLES['Head']})")
        self.set("Head", head)
        self.trunk_joint("Spine", hips, chest)
        self.trunk_joint("Neck", chest, head)
        for side in ("Left", "Right"):
            self.arm(side, chest, ends[side + "Hand"])
            self.leg(side, hips, ends[side + "Foot"])
        return HumanoidMatch(source=self.source.copy(), attach=self.attach.copy(), virtual=tuple(self.virtual))

    def trunk_joint(self, canon: str, below: int, above: int) -> None:
        k = self.pick(canon)
        between = self.path(below, above)[:-1]
        if k is None and between:
            # The first joint up; one that sits on the joint below and never turns says nothing.
            k = between[1] if len(between) > 1 and self.still_and_colocated(between[0]) else between[0]
        if k is None:
            self.set_virtual(canon, below, self.path(below, above))
        else:
            self.set(canon, k)

    def limb_joint(self, canon: str, role: str, side: str, before: list[int], fallback: int | None) -> int | None:
        k = self.pick(canon)
        if k is not None:
            return k
        named = [j for j in before if is_limb_word(self.m.names[j], role, side[0])]
        if not named:
            return fallback
        # A segment split in two (DAZ's lShldrBend, lShldrTwist) starts at its first joint.
        i = before.index(named[-1])
        while (i > 0 and is_segment_part(self.m.names[before[i]]) and before[i - 1] in named
               and side_and_base(self.m.names[before[i - 1]]) == side_and_base(self.m.names[before[i]])):
            i -= 1
        return before[i]

    def arm(self, side: str, chest: int, hand: int) -> None:
        p = self.path(chest, hand)
        self.set(side + "Hand", hand)
        lower = self.limb_joint(side + "LowerArm", "LowerArm", side, p[:-1], p[-2] if len(p) > 1 else None)
        if lower is None:
            raise self.fail(f"no {side.lower()} forearm between {self.m.names[chest]} and {self.m.names[hand]}")
        i = p.index(lower) if lower in p else 0
        upper = self.limb_joint(side + "UpperArm", "UpperArm", side, p[:i], p[i - 1] if i > 0 else None)
        if upper is None:
            raise self.fail(f"no {side.lower()} upper arm between {self.m.names[chest]} and {self.m.names[lower]}")
        self.set(side + "LowerArm", lower)
        self.set(side + "UpperArm", upper)
        i = p.index(upper) if upper in p else 0
        clav = self.limb_joint(side + "Shoulder", "Shoulder", side, p[:i], p[0] if i > 0 else None)
        if clav is None:
            self.set_virtual(side + "Shoulder", chest, self.path(chest, upper))
        else:
            self.set(side + "Shoulder", clav)

    def leg(self, side: str, hips: int, foot: int) -> None:
        p = self.path(hips, foot)
        self.set(side + "Foot", foot)
        lower = self.limb_joint(side + "LowerLeg", "LowerLeg", side, p[:-1], p[-2] if len(p) > 1 else None)
        i = p.index(lower) if lower in p else 0
        upper = self.limb_joint(side + "UpperLeg", "UpperLeg", side, p[:i], p[i - 1] if i > 0 else None)
        if lower is None or upper is None:
            raise self.fail(f"no {side.lower()} thigh and shin between {self.m.names[hips]} and {self.m.names[foot]}")
        self.set(side + "LowerLeg", lower)
        self.set(side + "UpperLeg", upper)
        toes = self.pick(side + "Toes")
        if toes is None:
            toes = self.shallowest(lambda n: is_limb_word(n, "Toes", side[0]), under=foot)
        if toes is None and self.children[foot]:
            toes = self.children[foot][0]
        if toes is not None:
            self.set(side + "Toes", toes)
            return
        end = self.m.end_sites.get(foot)
        if end is None or np.linalg.norm(end) <= self.tiny:
            raise self.fail(f"no {side.lower()} toes below {self.m.names[foot]} (neither a joint nor an End Site)")
        self.source[JOINT_INDEX[side + "Toes"]] = foot
        self.attach[JOINT_INDEX[side + "Toes"]] = end
        self.virtual.append(side + "Toes")
