"""The reach step as a graph: the torch twin of ``tracker_daemon/engines/reach.py``
(``ReachStep.solve``), for the tick graph, so that with the reach on a tick is still one
``session.run``.

The same arithmetic as the numpy step, in float64, with its branches as selections:

* head: one FK of the spine, then ``head_passes`` damped Jacobi passes: the three joints' turns
  from one pose in one step (``between`` and the slerp from identity as one power of a
  quaternion, three rows), each bone carrying the turns below it; the head takes the headset's
  rotation; the spine eases with the head's weight;
* limbs, the four at once (arms first): the FK from the eased spine (a leg's "shoulder" is an
  identity joint with no offset), the arms' clavicle turn for a controller out of reach
  (``reach.shoulder_turn``: its two arccos as float32 atans), ``analytic_ik.two_bone_ik`` with the network's elbow or knee
  as the pole, the two swings, the hand on the controller's rotation or the toes on the foot
  tracker's (the foot turned with them), the forearm's share of the hand's twist (arms), and each limb's easing slerp;
* the guards for degenerate vectors (a zero aim, opposite directions, a zero bone) are
  ``torch.where`` (opposite directions' inside an If); a weight of 0 passes the network's rotations through untouched, and with
  every weight 0 the solve is skipped altogether (``torch.cond``: an ONNX If).

Quaternion products are the MatMul forms of ``export/tick_graph.py`` (same-shape operands, or a
single row against a few). What it costs is onnxruntime's per-node overhead on its tiny nodes
(0.4-0.8 us each; a batched 3 x 3 MatMul is 1.6 us, so rotation matrices do not pay: tried 22 Dec 2026):
about 420 on a usual tick, of ~590 in all, since the clavicle turn (a controller beyond its arm's
reach), the easing slerps (a device easing in or out) and the swings' guard for opposite directions
sit in ONNX Ifs; the head's Jacobi passes are 48 nodes each (the bones and the target seen from the
Spine joint, which they never move; the cyclic solve before them was 128 a pass). Where a product's
result only feeds the next product, the constants of the two are one (``hamilton_sa``), and the
right operands of a chain of products are taken at once. Two traps of the
toolchain, kept out: onnxruntime's CPU kernels have no double Atan or Acos (:func:`_atan` is
float32), and the exporter's optimiser drops a scalar below 1e-8 added to a tensor as "x + 0"
(such constants are (1, 1) buffers).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from export.tick_graph import product_matrices
from tracker_daemon.engines.reach import (
    HEAD_PASSES,
    HEAD_SOLVE,
    JOINTS_OF_SENSOR,
    POLE_MIX,
    SHOULDER_GAIN,
    SHOULDER_PLANE,
    SHOULDER_REACH,
    SPINE,
    SPINE_SHARE,
    TWIST_TAPER_FROM,
    limbs,
)
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, N_JOINTS, PARENTS
from tracker_daemon.tracking.sensors import HEAD, N_SENSORS

J = JOINT_INDEX
HIPS, HEAD_JOINT = J["Hips"], J["Head"]
_NONE = N_JOINTS  # the extra row (identity rotation, zero offset) a leg's missing shoulder reads


def _f64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=float), dtype=torch.float64).clone()


def _long(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.long).clone()


def _pair_matrices() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """f = (u, v) (n, 6) -> ((f @ a) * (f @ b)) @ c = (u.v, u x v, u.u, v.v) (n, 6)."""
    a, b = np.zeros((6, 36)), np.zeros((6, 36))
    for i in range(6):
        for k in range(6):
            a[i, 6 * i + k] = 1.0
            b[k, 6 * i + k] = 1.0
    c = np.zeros((36, 6))
    for i in range(3):
        c[6 * i + 3 + i, 0] = 1.0  # u.v
        c[6 * i + i, 4] = 1.0  # u.u
        c[6 * (3 + i) + 3 + i, 5] = 1.0  # v.v
    for col, (i, k) in enumerate(((1, 2), (2, 0), (0, 1))):  # (u x v)_col = u_i v_k - u_k v_i
        c[6 * i + 3 + k, 1 + col] += 1.0
        c[6 * k + 3 + i, 1 + col] -= 1.0
    return a, b, c


def _atan(x: torch.Tensor) -> torch.Tensor:
    """atan in float32 (onnxruntime's CPU kernels have no double Atan, Acos or Asin): 6e-8 relative,
    a tenth of a micrometre on an arm's length."""
    return torch.atan(x.to(torch.float32)).to(torch.float64)


def _path_from_hips(j: int) -> list[int]:
    """The joints from the hips (not included) down to ``j``."""
    path = []
    while j != HIPS:
        path.append(int(j))
        j = int(PARENTS[j])
    return path[::-1]


def _unreached(local: torch.Tensor, *_: torch.Tensor) -> torch.Tensor:
    return local.to(torch.float64).clone()


def _the_first(a: torch.Tensor, *_: torch.Tensor) -> torch.Tensor:
    """``between``'s If when no two directions are opposite: the turns as they are."""
    return a.clone()


def _the_second(_a: torch.Tensor, b: torch.Tensor, _t: torch.Tensor) -> torch.Tensor:
    """The easing's If when every weight is 1: the solved rotations as they are."""
    return b.clone()


def _cross_with(axis: np.ndarray) -> np.ndarray:
    """M (3, 3) with u @ M = u x axis."""
    return np.stack([np.cross(e, axis) for e in np.eye(3)])


class ReachGraph(nn.Module):
    """local (J, 4) the network's rotations, target_pos (6, 3) and target_rot (6, 4) float64 the
    sensors' fed joints (the root at target_pos[0]), offsets (J, 3) the user's skeleton, weight
    (6,) float64 per sensor -> local rotations (J, 4) float64 with the reach applied:
    ``ReachStep(offsets, legs=, head_passes=, twist_share=, shoulder_turn_deg=, pole_mix=).solve(local, target_pos[0], target_pos,
    target_rot, weight)``."""

    def __init__(self, legs: bool = True, head_passes: int = HEAD_PASSES, twist_share: float = 0.5,
                 shoulder_turn_deg: float = 20.0, pole_mix: float = POLE_MIX, head_solve: str = HEAD_SOLVE,
                 spine_share=SPINE_SHARE) -> None:
        super().__init__()
        if head_solve != HEAD_SOLVE:
            raise ValueError(f"reach graph: head_solve {head_solve!r}: only {HEAD_SOLVE!r} is built")
        self.legs, self.head_passes, self.twist_share = bool(legs), int(head_passes), float(twist_share)
        self.shoulder_most = float(np.radians(shoulder_turn_deg))
        # the ramp's constants as tensors: a Python float read inside torch.cond's branch turns symbolic
        # when eager torch.cond compiles it again for another setting
        most = max(self.shoulder_most, 1e-12)
        self.register_buffer("half_most", _f64([[0.5 * most]]))
        self.register_buffer("gain_per_most", _f64([[SHOULDER_GAIN / most]]))
        self.pole_mix = float(pole_mix)
        self.mixing = self.pole_mix > 0  # (a bool: torch.cond's branch reads it; a float there turns symbolic)
        mats = product_matrices()
        for k, v in mats.items():
            self.register_buffer(k, _f64(v))
        self.register_buffer("hamilton_v", _f64(mats["hamilton"][:, 1:]))  # the vector part alone
        # q (0, v)'s products, taken on to the next product's left operand in one constant (a rotation's
        # first product is never needed itself)
        self.register_buffer("hamilton_sa", _f64(mats["hamilton"] @ mats["sa"]))
        for k, v in zip(("pair_a", "pair_b", "pair_c"), _pair_matrices()):
            self.register_buffer(k, _f64(v))
        self.register_buffer("cross_x", _f64(_cross_with(np.array([1.0, 0.0, 0.0]))))
        self.register_buffer("cross_y", _f64(_cross_with(np.array([0.0, 1.0, 0.0]))))
        self.register_buffer("identity", _f64([[1.0, 0.0, 0.0, 0.0]]))
        # two_bone_ik's 1e-9 m short of straight, as a (1, 1) tensor: the exporter's optimiser drops a
        # scalar added or subtracted below 1e-8 as "x + 0" (onnxscript's no-op rules match with tolerance)
        self.register_buffer("straight_slack", _f64([[1e-9]]))
        # a nanometre inside the reach still runs the clavicles' turn (the numpy step's own test is phi > psi)
        self.register_buffer("reach_slack", _f64([[-1e-9]]))
        # head: the spine chain's FK (offsets of Spine, Chest, Neck, Head), then per pass the three joints'
        # shares of their aims, from the bones and the target seen from the Spine joint
        spine_rows = [*SPINE, HEAD_JOINT]
        self.register_buffer("spine_rows", _long(spine_rows))
        self.register_buffer("spine_only", _long(SPINE))
        # per pass, from the three bones B (Spine->Chest, Chest->Neck, Neck->Head): the head less each pivot
        # (head_of @ B) and each pivot less the Spine joint (pivot_of @ B)
        self.register_buffer("head_of", _f64(np.triu(np.ones((3, 3)))))
        self.register_buffer("pivot_of", _f64(np.tril(np.ones((3, 3)), -1)))
        self.register_buffer("spine_share", _f64(np.reshape(np.asarray(spine_share, dtype=float), (len(SPINE), 1))))
        # limbs, arms first, each as its chain from the hips (a leg's padded in front with identity
        # joints without offsets); the spine's joints read from the eased spine (rows J+1..)
        order = sorted(limbs(), key=lambda limb: limb.toes is not None)
        self.n_arms = sum(limb.toes is None for limb in order)
        paths = [_path_from_hips(limb.end) for limb in order]
        self.depth = depth = max(len(path) for path in paths)
        paths = [[_NONE] * (depth - len(path)) + path for path in paths]
        if any(path[-3:] != [limb.upper, limb.lower, limb.end] for path, limb in zip(paths, order)):
            raise ValueError("reach graph: a limb's chain is not upper, lower, end")
        row_of = {j: N_JOINTS + 1 + r for r, j in enumerate(spine_rows)}
        steps = np.array(paths).T  # (depth, limbs)
        self.register_buffer("path_rot", _long([row_of.get(j, j) for j in steps.reshape(-1)]))
        # the offsets' table: the skeleton's, a zero row (_NONE), and with pole_mix the arms' share of the IK
        # baseline's elbow direction (legs: zero), an extra step of the FK's turned by the chest: its row of Q
        # is the pole plus that (``tri``'s last row: the lower joint's step, p_lower - a, and itself)
        mix = [self.pole_mix * limb.ik_pole for limb in order]  # (turned by G[-5]: the chest, a leg's the hips)
        self.register_buffer("extra_off", _f64([np.zeros(3), *mix] if self.pole_mix > 0 else [np.zeros(3)]))
        extra_steps = [N_JOINTS + 1 + i for i in range(len(order))] if self.pole_mix > 0 else []
        self.register_buffer("path_off", _long([*steps.reshape(-1), *extra_steps]))
        tri = np.tril(np.ones((depth, depth)))
        if self.pole_mix > 0:
            tri = np.block([[tri, np.zeros((depth, 1))], [np.eye(depth)[depth - 2], np.ones(1)]])
        self.register_buffer("tri", _f64(tri))
        self.register_buffer("toes_idx", _long([_NONE if limb.toes is None else limb.toes for limb in order]))
        shoulders = [limb.shoulder for limb in order[: self.n_arms]]
        if any(path[-4] != sh for path, sh in zip(paths, shoulders)):
            raise ValueError("reach graph: an arm's upper joint is not on its shoulder")
        self.register_buffer("shoulder_idx", _long(shoulders))
        self.register_buffer("fallback_pole", _f64([limb.fallback_pole for limb in order]))
        self.register_buffer("is_arm", torch.tensor([[limb.toes is None] for limb in order]))
        sensors = [limb.sensor for limb in order]
        self.register_buffer("limb_sensor", _long(sensors))
        self.register_buffer("share", _f64([[self.twist_share]] * self.n_arms))
        serve = np.ones(N_SENSORS)  # legs off: the feet's weights count as 0
        if not self.legs:
            serve[[limb.sensor for limb in order if limb.toes is not None]] = 0.0
        self.register_buffer("serve", _f64(serve))
        # the output: each joint from the network (rows 0..J-1), the spine (J..J+3) or the limbs
        # (J+4..: the uppers, lowers and ends of the four limbs, then the legs' toes, then the arms' shoulders)
        limb_rows = [*steps[-3], *steps[-2], *steps[-1], *(limb.toes for limb in order if limb.toes is not None),
                     *shoulders]
        pick = list(range(N_JOINTS))
        for r, j in enumerate(spine_rows + limb_rows):
            pick[j] = N_JOINTS + r
        self.register_buffer("pick", _long(pick))
        self.register_buffer("limb_rows", _long(limb_rows))
        row_sensor = sensors * 3 + sensors[self.n_arms:] + sensors[: self.n_arms]
        self.register_buffer("row_weight", _long(row_sensor))
        jw = [N_SENSORS] * N_JOINTS  # per joint, its sensor's weight (index 6: a constant 1)
        for j in spine_rows:
            jw[j] = HEAD
        for j, k in zip(limb_rows, row_sensor):
            jw[j] = k
        self.register_buffer("joint_weight", _long(jw))
        if sorted(spine_rows) != sorted(JOINTS_OF_SENSOR[HEAD].tolist()):
            raise ValueError("reach graph: the head's joints differ from the numpy step's")
        for k in sensors:
            if sorted(j for j, r in zip(limb_rows, row_sensor) if r == k) != sorted(JOINTS_OF_SENSOR[k].tolist()):
                raise ValueError("reach graph: a limb's joints differ from the numpy step's")

    # ------------------------------------------------------------------ quaternion algebra

    def mul(self, a: torch.Tensor, b: torch.Tensor, sa: str = "sa", sb: str = "sb") -> torch.Tensor:
        return self.mul_taken(a, torch.matmul(b, getattr(self, sb)), sa)

    def mul_taken(self, a: torch.Tensor, b_sb: torch.Tensor, sa: str = "sa") -> torch.Tensor:
        """``mul`` with the right operand already taken through ``sb`` (a chain's, all at once)."""
        return torch.matmul(torch.matmul(a, getattr(self, sa)) * b_sb, self.hamilton)

    def rotate(self, q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """q (0, v) q* for unit q: (n or 1, 4), (n, 3) -> (n, 3)."""
        m_sa = torch.matmul(torch.matmul(q, self.sa) * torch.matmul(v, self.sb_pure), self.hamilton_sa)
        return torch.matmul(m_sa * torch.matmul(q, self.sb_conj), self.hamilton_v)

    @staticmethod
    def normalize(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
        return q / torch.clamp_min(torch.linalg.vector_norm(q, dim=-1, keepdim=True), eps)

    def pair(self, f: torch.Tensor) -> torch.Tensor:
        """f = (u, v) (n, 6) -> (n, 6): u.v, u x v, u.u, v.v."""
        return torch.matmul(torch.matmul(f, self.pair_a) * torch.matmul(f, self.pair_b), self.pair_c)

    def between(self, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``quat.between`` (n, 3), (n, 3) -> (n, 4), opposite directions included."""
        g = self.pair(torch.cat([u, v], dim=-1))
        dot, c, lengths = torch.split(g, [1, 3, 2], dim=-1)  # (one node; slices are one each)
        nn_ = torch.sqrt(torch.prod(lengths, dim=-1, keepdim=True))  # |u| |v|
        q = torch.cat([nn_ + dot, c], dim=-1)
        # (an If: directions exactly opposite are rare, and their guard is half the nodes; the test as a
        # float min, one node, where torch.any is three)
        gap = dot - (-1.0 + 1e-9) * nn_
        q = torch.cond(torch.amin(gap, dim=(0, 1)) < 0.0, self._half_turns, _the_first, (q, u, lengths, gap))
        return self.normalize(q)

    def _half_turns(self, q, u, lengths, gap) -> torch.Tensor:
        """``between`` where u and v are opposite: half a turn about an axis orthogonal to u (u x X, else u x Y)."""
        uu = lengths[:, 0:1]
        ox = torch.matmul(u, self.cross_x)
        small = torch.sum(ox * ox, dim=-1, keepdim=True) < 1e-12 * uu
        ortho = torch.where(small, torch.matmul(u, self.cross_y), ox)
        return torch.where(gap < 0.0, torch.cat([torch.zeros_like(uu), ortho], dim=-1), q)

    def aim(self, f: torch.Tensor, share: torch.Tensor) -> torch.Tensor:
        """``slerp(identity, between(a, b), share)`` for rows f = (a, b) (n, 6), share (n, 1); identity where a or b is
        shorter than a micrometre (the numpy step skips the turn: a headset's joint on a spine joint, to
        rounding, would aim it anywhere); a turn from exactly opposite directions is left undone (numpy picks
        any axis; no spine and headset meet that)."""
        g = self.pair(f)
        dot, c, lengths = torch.split(g, [1, 3, 2], dim=-1)
        x = torch.sqrt(torch.prod(lengths, dim=-1, keepdim=True)) + dot  # |a||b| + a.b
        nc = torch.linalg.vector_norm(c, dim=-1, keepdim=True)
        # between(a, b) is (x, c) / |(x, c)|, of half angle h = atan(|c| / x) (x >= 0: |a||b| >= -a.b)
        part = share * _atan(nc / torch.clamp_min(x, 1e-300))
        turn = torch.cat([torch.cos(part), torch.sin(part) * c / torch.clamp_min(nc, 1e-300)], dim=-1)
        return torch.where(torch.amin(lengths, dim=-1, keepdim=True) >= 1e-12, turn, self.identity)

    def slerp(self, a: torch.Tensor, b: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``quat.slerp`` (n, 4), (n, 4), t (n, 1); b itself where t >= 1 (the numpy step does not
        slerp then), in an ONNX If that every tick with its devices settled (t all 1) skips."""
        b = b.clone()  # (torch.cond's operands may not alias: b is often a view)
        return torch.cond(torch.amin(t, dim=(0, 1)) >= 1.0, _the_second, self._slerp, (a, b, t))

    def _slerp(self, a: torch.Tensor, b: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        bb = torch.where(torch.sum(a * b, dim=-1, keepdim=True) < 0, -b, b)
        # the angle as 2 atan(|a - b| / |a + b|) (numpy: arccos(|a . b|); no double Acos here), and
        # at least 1e-9 (numpy's linear blend below 1e-6: the same to 1e-18)
        theta = torch.clamp_min(2.0 * _atan(torch.linalg.vector_norm(a - bb, dim=-1, keepdim=True)
                                            / torch.linalg.vector_norm(a + bb, dim=-1, keepdim=True)), 1e-9)
        s = torch.sin(theta)
        out = self.normalize(torch.sin((1.0 - t) * theta) / s * a + torch.sin(t * theta) / s * bb)
        return torch.where(t >= 1.0, b, out)

    # ------------------------------------------------------------------ the solve

    def forward(self, local: torch.Tensor, target_pos: torch.Tensor, target_rot: torch.Tensor,
                offsets: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        # an ONNX If: every weight 0 (--reach off, a plain infer, every device lost) costs ~10 us, not the solve
        return torch.cond(torch.sum(weight) > 0.0, self._solve, _unreached,
                          (local, target_pos, target_rot, offsets, weight))

    def _solve(self, local: torch.Tensor, target_pos: torch.Tensor, target_rot: torch.Tensor,
               offsets: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
        raw = local.to(torch.float64)
        net = self.normalize(raw)
        o = offsets.to(torch.float64)
        w = torch.cat([weight.to(torch.float64) * self.serve, torch.ones(1, dtype=torch.float64)]).reshape(-1, 1)
        root = target_pos[0:1]
        # the devices' rotations unit once here, so that no product after needs normalising (numpy normalises
        # each: the same rotations to rounding)
        tq = self.normalize(target_rot.to(torch.float64))
        spine = self._head(net, root, target_pos[HEAD : HEAD + 1], tq[HEAD : HEAD + 1], o)
        spine = self.slerp(torch.index_select(net, 0, self.spine_rows), spine, w[HEAD : HEAD + 1])
        solved = self._limbs(raw, net, spine, root, target_pos, tq, o)
        solved = self.slerp(torch.index_select(net, 0, self.limb_rows), solved, torch.index_select(w, 0, self.row_weight))
        out = torch.index_select(torch.cat([raw, spine, solved], dim=0), 0, self.pick)
        # every joint of a sensor at weight 0: the network's rotation as it came, bit for bit
        return torch.where(torch.index_select(w, 0, self.joint_weight) <= 0.0, raw, out)

    def _head(self, net, root, tp, tq, o) -> torch.Tensor:
        """Spine, Chest, Neck, Head local rotations (4, 4) aiming the head at ``tp`` (1, 3)."""
        r0 = net[0:1]
        own = torch.split(torch.matmul(torch.index_select(net, 0, self.spine_only), self.sb), 1, dim=0)  # (each product's right operand)
        rot = [r0]
        for right in own:
            rot.append(self.mul_taken(rot[-1], right))
        R = torch.cat(rot[1:], dim=0)  # world S, C, N
        # each joint's offset turned by its parent's world rotation, summed up the chain
        first, B = torch.split(self.rotate(torch.cat([r0, R], dim=0), torch.index_select(o, 0, self.spine_rows)), [1, 3], dim=0)
        to_target = tp - (root + first)  # from the Spine joint, which the passes do not move
        for _ in range(self.head_passes):  # Jacobi: the three aims from one pose (reach.ReachStep._head)
            B, R = self._head_pass(B, R, to_target)
        parents = torch.cat([r0, R], dim=0)  # Hips, S, C, N
        children = torch.cat([R, tq], dim=0)  # S, C, N, the headset's joint
        return self.mul(parents, children, sa="sa_conj")  # (products of unit quaternions: unit to 1e-16)

    def _head_pass(self, B, R, to_target) -> tuple[torch.Tensor, torch.Tensor]:
        """One pass: the spine's bones B (3, 3) and world rotations R (3, 4) turned by their shares of their
        aims at the headset's joint (``to_target`` (1, 3) from the Spine joint)."""
        aims = torch.cat([torch.matmul(self.head_of, B), to_target - torch.matmul(self.pivot_of, B)], dim=-1)
        t0, t1, t2 = torch.split(self.aim(aims, self.spine_share), 1, dim=0)  # (3, 4) the three turns
        t01 = self.mul(t0, t1)
        below = torch.cat([t0, t01, self.mul(t01, t2)], dim=0)  # each bone's turns below it
        return self.rotate(below, B), self.mul(below, R)

    def _limbs(self, raw, net, spine, root, tp, tq, o) -> torch.Tensor:
        """The limbs' solved rotations: uppers (4), lowers (4), ends (4), the legs' toes (2), the arms'
        shoulders (2)."""
        r0 = net[0:1]
        n = len(self.limb_sensor)
        L = torch.index_select(torch.cat([net, self.identity, spine], dim=0), 0, self.path_rot)
        L = torch.split(torch.matmul(L, self.sb), n, dim=0)
        ext_o = torch.cat([o, self.extra_off], dim=0)
        O = torch.index_select(ext_o, 0, self.path_off)
        G = [r0]
        for right in L:  # each step's right operands (@ sb), all at once above
            G.append(self.mul_taken(G[-1], right))
        G = G[1:]
        mixing = self.mixing  # one more step: the IK baseline's elbow direction, turned by the chest
        rows = self.depth + mixing
        turns = [r0.expand(n, 4), *G[:-1]] + ([G[-5]] if mixing else [])
        steps = self.rotate(torch.cat(turns, dim=0), O).reshape(rows, n * 3)
        Q = torch.matmul(self.tri, steps).reshape(rows, n, 3)  # from the root
        P = root.reshape(1, 3) + Q
        g0, g1, g2, _ = G[-4:]  # the upper's parent, upper, lower (the end's is solved anew)
        a, p_lower, p_end = P[self.depth - 3], P[self.depth - 2], P[self.depth - 1]
        t_pos, t_rot = torch.index_select(tp, 0, self.limb_sensor), torch.index_select(tq, 0, self.limb_sensor)
        # the hand takes the controller's rotation; the foot the foot tracker's, less the network's bend of the toes
        toes_net = torch.index_select(torch.cat([net, self.identity], dim=0), 0, self.toes_idx)
        end_rot = self.mul(t_rot, toes_net, sb="sb_conj")  # (the arms' "toes" are the identity: exactly t_rot)
        target = t_pos - self.rotate(end_rot, torch.index_select(ext_o, 0, self.toes_idx))  # (arms: no offset)
        bones = O[(self.depth - 2) * n : self.depth * n]  # the lower and end joints' offsets
        l1, l2 = torch.split(torch.linalg.vector_norm(bones, dim=-1, keepdim=True), n, dim=0)
        na = self.n_arms
        shoulder = torch.index_select(raw, 0, self.shoulder_idx)  # (no turn: as the network gave it)
        pole = p_lower - a
        bend = Q[-1] if mixing else pole  # the two-bone solve's pole (reach.ReachStep.pole_mix): pole + the mix
        if self.shoulder_most > 0:
            # the clavicle's world turn (identity for the legs: their "shoulder" row is the root), folded into
            # the first swing: the upper arm's joint and the elbow's direction are turned, the rest follows
            # from swing1 * turn. Only a controller beyond its arm's reach turns a clavicle (the numpy step's
            # phi > psi is overshoot > 0), so the turn's nodes sit in an ONNX If that most ticks skip.
            reach = (l1 + l2) * SHOULDER_REACH
            beyond = torch.amax((torch.linalg.vector_norm(target - a, dim=-1, keepdim=True) - reach)[:na], dim=(0, 1))
            a, pole, bend, g0, shoulder, turn = torch.cond(
                beyond > self.reach_slack, self._turn_shoulders, self._keep_shoulders,
                (P, target, reach, pole, bend, g0, shoulder, G[-5]))  # (operands may not alias: P, not its rows)
        u1, u2 = self._two_bone(a, target, l1, l2, bend)
        swing1 = self.between(pole, u1)
        if self.shoulder_most > 0:
            swing1 = self.mul(swing1, turn)
        g_upper = self.mul(swing1, g1)
        swing2 = self.between(self.rotate(swing1, p_end - p_lower), u2)
        g_lower = self.mul(swing2, self.mul(swing1, g2))
        # upper, lower, end and the legs' toes, each from its parent's world rotation, in one product (numpy
        # normalises each product on the way; products of unit quaternions stay unit to 1e-16)
        local = self.mul(torch.cat([g0, g_upper, g_lower, end_rot[na:]], dim=0),
                         torch.cat([g_upper, g_lower, end_rot, t_rot[na:]], dim=0), sa="sa_conj")
        if self.twist_share > 0:
            upper, arm_lower, leg_lower, arm_end, rest = torch.split(
                local, [n, na, n - na, na, local.shape[0] - 2 * n - na], dim=0)
            arm_lower, arm_end = self._share_twist(arm_lower, arm_end, bones[n : n + na])
            return torch.cat([upper, arm_lower, leg_lower, arm_end, rest, shoulder], dim=0)
        return torch.cat([local, shoulder], dim=0)

    def _turn_shoulders(self, P, target, reach, pole, bend, g0, shoulder, g_chest):
        """The clavicles' turns applied: the limbs' chains' joint positions P (depth, n, 3), wrist targets,
        reach (n, 1), the poles, the upper arms' parents' world rotations g0, the network's shoulder rotations
        (arms) and the chest's world rotation -> (upper-arm joints, pole, bend, g0, shoulder, turn) turned."""
        s, a = P[self.depth - 4], P[self.depth - 3]  # shoulder and upper-arm joints
        n = a.shape[0]
        turn, on = self._shoulder_turn(s, a, target, reach)
        mixing = self.mixing
        moved = [a - s, pole] + ([bend] if mixing else [])
        turned, pole, *rest = torch.split(self.rotate(torch.cat([turn] * len(moved), dim=0),
                                                      torch.cat(moved, dim=0)), [n] * len(moved), dim=0)
        bend = rest[0] if mixing else pole
        g0 = self.mul(turn, g0)
        # (a product of unit quaternions: unit to 1e-16, as the numpy step's normalised one)
        shoulder = torch.where(on[: self.n_arms], self.mul(g_chest, g0, sa="sa_conj")[: self.n_arms], shoulder)
        # (torch.cond's outputs may not alias each other: the split's parts are views of one tensor)
        return s + turned, pole.clone(), bend.clone(), g0, shoulder, turn

    def _keep_shoulders(self, P, target, reach, pole, bend, g0, shoulder, g_chest):
        """No controller beyond its arm's reach: everything as it was, and identity turns."""
        a = P[self.depth - 3]
        return a.clone(), pole.clone(), bend.clone(), g0.clone(), shoulder.clone(), self.identity.expand(a.shape[0], 4).clone()

    def _shoulder_turn(self, s, a, target, reach) -> tuple[torch.Tensor, torch.Tensor]:
        """``reach.shoulder_turn`` on the limbs (the legs never turn): shoulder joints, upper-arm joints,
        wrist targets (n, 3), reach (n, 1) -> the world turns (n, 4) (identity where none) and where there
        is one (n, 1)."""
        u, v = a - s, target - s
        g = self.pair(torch.cat([u, v], dim=-1))
        dot, normal, lengths = torch.split(g, [1, 3, 2], dim=-1)
        c, t = torch.split(torch.sqrt(lengths), [1, 1], dim=-1)
        n = torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
        ct = c * t
        # both angles as atans (no double Acos here), in one: phi = 2 atan(|u x v| / (|u||v| + u.v)) and
        # arccos(x) = 2 atan(sqrt((1 - x) / (1 + x))) (x = -1: atan(inf), pi / 2); a zero clavicle or
        # target, or the two opposite, make NaNs here, and ``on`` false: no turn
        x = torch.clamp((torch.sum(lengths, dim=-1, keepdim=True) - reach * reach) / (2.0 * ct), -1.0, 1.0)
        phi, psi = torch.split(_atan(torch.cat([n / (ct + dot), torch.sqrt((1.0 - x) / (1.0 + x))], dim=-1)),
                               [1, 1], dim=-1)  # (halves of the angles: the turn's quaternion wants half of it)
        overshoot = torch.linalg.vector_norm(target - a, dim=-1, keepdim=True) - reach
        ramp = self.half_most * torch.tanh(overshoot * self.gain_per_most / c)  # (half the ramp)
        on = (n > SHOULDER_PLANE * ct) & (phi > psi) & self.is_arm
        half = torch.where(on, torch.minimum(phi - psi, ramp), torch.zeros_like(phi))
        turn = torch.cat([torch.cos(half), torch.sin(half) * normal / torch.clamp_min(n, 1e-300)], dim=-1)
        return turn, on

    def _two_bone(self, a, target, l1, l2, pole) -> tuple[torch.Tensor, torch.Tensor]:
        """``analytic_ik.two_bone_ik``'s bone directions (n, 3) each."""
        v = target - a
        d0 = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
        u = v / torch.clamp_min(d0, 1e-9)
        d = torch.minimum(torch.maximum(d0, torch.abs(l1 - l2) + 1e-6), l1 + l2 - self.straight_slack)
        cos_a = torch.clamp((l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d), -1.0, 1.0)
        sin_a = torch.sqrt(1.0 - cos_a * cos_a)
        p = pole - torch.sum(pole * u, dim=-1, keepdim=True) * u
        pn = torch.linalg.vector_norm(p, dim=-1, keepdim=True)
        f = self.fallback_pole - torch.sum(self.fallback_pole * u, dim=-1, keepdim=True) * u
        f = f / torch.clamp_min(torch.linalg.vector_norm(f, dim=-1, keepdim=True), 1e-9)
        n = torch.where(pn < 1e-4, f, p / torch.clamp_min(pn, 1e-9))
        u1 = cos_a * u + sin_a * n  # (the elbow at a + l1 u1; numpy: (mid - a) / l1, the same to rounding)
        w2 = d * u - l1 * u1  # the wrist target less the elbow
        u2 = w2 / torch.clamp_min(torch.linalg.vector_norm(w2, dim=-1, keepdim=True), 1e-9)
        return u1, u2

    def _share_twist(self, lower, end, bone) -> tuple[torch.Tensor, torch.Tensor]:
        """``reach._share_twist`` on the arms (n, 4), (n, 4), the hand's bone (n, 3)."""
        n = torch.linalg.vector_norm(bone, dim=-1, keepdim=True)
        axis = bone / torch.clamp_min(n, 1e-9)
        x, v = torch.split(end, [1, 3], dim=-1)
        y = torch.sum(v * axis, dim=-1, keepdim=True)
        # atan2 folded into [-90, 90] degrees (the twist the short way round) is atan(y / x)
        half = _atan(y / torch.where(x == 0.0, torch.full_like(x, 1e-300), x))
        # reach.twist_taper: the share fades out between 120 and 180 degrees of twist
        u = torch.clamp((torch.abs(half) - TWIST_TAPER_FROM) / (np.pi / 2.0 - TWIST_TAPER_FROM), 0.0, 1.0)
        part = torch.where(n < 1e-9, torch.zeros_like(half), self.share * (1.0 - u * u * (3.0 - 2.0 * u)) * half)
        t = torch.cat([torch.cos(part), torch.sin(part) * axis], dim=-1)
        return self.mul(lower, t), self.mul(t, end, sa="sa_conj")
