"""Generator and learned IK on a real batch: shapes, losses go down, the spine is untouched."""
from __future__ import annotations

import pytest
import torch

from model.config import ModelConfig
from model.data import Augment, NormStats, WindowSampler, list_bvh_files, load_motions
from model.generator import Generator
from model.ik import LearnedIK, fk_root_space, split_dq
from model.losses import loss_dq
from model.trainer import Trainer
from tracker_daemon.kinematics.skeleton import SPINE_JOINTS


@pytest.fixture(scope="module")
def sampler(bundled_data_dir):
    files = list_bvh_files(bundled_data_dir / "dataset-2")[:3]
    return WindowSampler(load_motions(files, cache_dir=None), augment=Augment(dropout_prob=0.3), seed=0)


@pytest.fixture(scope="module")
def batch(sampler):
    return sampler.batch(16)


def _trainer(sampler, seed=0):
    torch.manual_seed(seed)
    cfg = ModelConfig(ik_frames=8)
    norm = NormStats.compute(sampler, n_batches=1, batch_size=64)
    return Trainer(cfg, Generator(cfg), LearnedIK(cfg), norm)


def test_generator_shapes_and_unit_dqs(sampler, batch):
    tr = _trainer(sampler)
    t = tr.tensors(batch)
    out = tr.gen(t["qsn"], t["dn"], t["sn"])
    assert out.shape == (16, 64, 21, 8)
    raw = tr.gen.denormalize(out)
    assert torch.allclose(raw[..., :4].norm(dim=-1), torch.ones(16, 64, 21), atol=1e-4)
    # static/dynamic split gives the same result (the export path)
    out2 = tr.gen.dynamic(t["qsn"], t["dn"], tr.gen.static_features(t["sn"]))
    assert torch.equal(out, out2)


def test_gradient_steps_lower_each_loss(sampler, batch):
    tr = _trainer(sampler)
    first = tr.step(batch)
    for _ in range(4):
        last = tr.step(batch)
    assert last["l_dq"] < first["l_dq"]
    assert last["l_ik"] < first["l_ik"]
    assert last["l_s"] < first["l_s"]


def test_ik_never_changes_the_spine(sampler, batch):
    tr = _trainer(sampler)
    torch.nn.init.normal_(tr.ik.mlps[0].net[-1].weight, std=0.5)  # a non-trivial IK
    for m in tr.ik.mlps:
        torch.nn.init.normal_(m.net[-1].bias, std=0.5)
    t = tr.tensors(batch)
    with torch.no_grad():
        pred = tr.gen(t["qsn"], t["dn"], t["sn"])
        gen_dq, sparse, offsets, _, _ = tr._ik_inputs(t, pred)
        gen_rot, ik_rot = tr.ik.from_dq(gen_dq, sparse, offsets)
    spine = list(SPINE_JOINTS)
    assert torch.equal(ik_rot[:, spine], gen_rot[:, spine])
    limbs = [j for j in range(21) if j not in spine]
    assert not torch.allclose(ik_rot[:, limbs], gen_rot[:, limbs])
    # FK positions of the spine are unchanged too
    assert torch.equal(fk_root_space(ik_rot, offsets)[:, spine], fk_root_space(gen_rot, offsets)[:, spine])


def test_ik_input_noise_turns_only_the_limbs_the_ik_reads(sampler, batch):
    from model.kinematics import quat as tquat

    tr = _trainer(sampler)
    t = tr.tensors(batch)
    with torch.no_grad():
        pred = tr.gen(t["qsn"], t["dn"], t["sn"])
        gen_dq, sparse, offsets, _, _ = tr._ik_inputs(t, pred)
        torch.manual_seed(1)
        perturb = tr.ik.limb_perturbation(gen_dq.shape[0], 10.0, gen_dq)
        clean, seen = tr.ik.from_dq(gen_dq, sparse, offsets, perturb)  # an untrained IK: what it read
    assert torch.equal(clean, split_dq(gen_dq)[0])  # the generator's pose comes back clean (for L_Reg)
    spine = list(SPINE_JOINTS)
    limbs = [j for j in range(21) if j not in spine]
    assert torch.equal(perturb[:, spine], perturb.new_tensor([1.0, 0, 0, 0]).expand(len(perturb), len(spine), 4))
    assert torch.allclose(seen[:, spine], clean[:, spine])
    turn = tquat.mul(seen[:, limbs], tquat.conj(clean[:, limbs]))
    deg = torch.rad2deg(2 * torch.atan2(turn[..., 1:].norm(dim=-1), turn[..., 0].abs()))
    assert 10.0 < deg.median().item() < 20.0  # a rotation vector of sd 10 deg per axis: median ~15 deg
    # and training with it runs and lowers the IK's loss on clean input (what evaluate sees)
    tr2 = Trainer(ModelConfig(ik_frames=8, ik_input_noise_deg=5.0), tr.gen, tr.ik, tr.norm)
    before = tr2.evaluate([batch])["l_ik"]
    for _ in range(5):
        tr2.step(batch)
    assert tr2.evaluate([batch])["l_ik"] < before


def test_head_network_turns_the_spine_first_and_the_limbs_follow_it(sampler, batch):
    """ik_head (ours): the fifth network moves Spine..Head and nothing else; the limbs then read the
    corrected spine, so their positions are where that spine puts them."""
    from model.ik import with_head_network

    tr = _trainer(sampler)
    for m in tr.ik.mlps:  # a non-trivial four-limb IK
        torch.nn.init.normal_(m.net[-1].bias, std=0.2)
    cfg = ModelConfig(ik_frames=8, ik_head=True)
    head = with_head_network(tr.ik, cfg)
    assert len(head.mlps) == 5 and head.stages == [[4], [0, 1, 2, 3]]
    t = tr.tensors(batch)
    with torch.no_grad():
        pred = tr.gen(t["qsn"], t["dn"], t["sn"])
        gen_dq, sparse, offsets, _, _ = tr._ik_inputs(t, pred)
        _, four = tr.ik.from_dq(gen_dq, sparse, offsets)
        _, five = head.from_dq(gen_dq, sparse, offsets)
        assert torch.allclose(four, five, atol=1e-6)  # its last layer starts at zero: the four-limb IK's pose
        torch.nn.init.normal_(head.mlps[4].net[-1].bias, std=0.2)
        gen_rot, turned = head.from_dq(gen_dq, sparse, offsets)
        spine = list(SPINE_JOINTS)
        assert torch.equal(turned[:, 0], gen_rot[:, 0])  # the hips stay the root's
        assert not torch.allclose(turned[:, spine[1:]], gen_rot[:, spine[1:]])
        # the limbs: the four networks on the turned spine (not on the generator's)
        alone = LearnedIK(ModelConfig(ik_frames=8, ik_head=True))
        alone.load_state_dict(head.state_dict())
        alone.stages = [[4]]
        spine_only = alone(gen_rot, offsets, *reversed(split_dq(sparse)))
        alone.stages = [[0, 1, 2, 3]]
        assert torch.equal(alone(spine_only, offsets, *reversed(split_dq(sparse))), turned)
    # training pulls the head onto the headset: the ground truth's pose with its spine turned as the
    # pose the IK reads, the head's error falls
    from model.kinematics import quat as tquat
    from model.losses import loss_ik

    head = LearnedIK(cfg)  # untrained: the limbs' networks start at zero too
    opt = torch.optim.AdamW(head.parameters(), lr=1e-3)
    gt, sparse, offsets = t["q"].flatten(0, 1), t["q_sparse"].flatten(0, 1), t["s"][:, None].expand(-1, 64, -1, -1)
    gt, sparse, offsets = gt[::8], sparse[::8], offsets.flatten(0, 1)[::8]
    gt_rot, gt_pos = split_dq(gt)
    rv = torch.zeros(len(gt), 21, 3)
    rv[:, 1:5] = torch.randn(len(gt), 4, 3, generator=torch.Generator().manual_seed(0)) * 0.1
    perturb = tquat.from_rotvec(rv)
    errors = []
    for _ in range(30):
        clean, rot = head.from_dq(gt, sparse, offsets, perturb)
        errors.append((fk_root_space(rot, offsets)[:, 4] - gt_pos[:, 4]).norm(dim=-1).mean().item())
        li = loss_ik(rot, clean, offsets, gt_pos, gt_rot, 0.1, 10.0, head.end_effectors, head.inner_joints)
        opt.zero_grad()
        li.total.backward()
        opt.step()
    assert errors[-1] < 0.8 * errors[0]


def test_untrained_ik_is_identity_and_fk_matches_targets(sampler, batch):
    tr = _trainer(sampler)
    t = tr.tensors(batch)
    q = t["q"][:, -1]
    rot, pos = split_dq(q)
    # root-space FK of the ground-truth rotations reproduces the ground-truth positions
    assert torch.allclose(fk_root_space(rot, t["s"]), pos, atol=1e-4)
    out = tr.ik(rot, t["s"], pos[:, [0, 16, 20, 4, 8, 12]], rot[:, [0, 16, 20, 4, 8, 12]])
    assert torch.allclose(out, rot, atol=1e-6)
    assert loss_dq(t["qn"], t["qn"]) == 0


def test_the_shipped_preset_builds_the_shipped_network(onnx_model):
    """`--capacity shipped` is the network the shipped checkpoint holds (the levers may change, the
    architecture fields may not), and ModelConfig() is still the `default` preset."""
    from model.checkpoint import load_checkpoint
    from model.config import CAPACITY

    ck = load_checkpoint(onnx_model["checkpoint"])
    cfg = ModelConfig(**CAPACITY["shipped"])
    for fresh, shipped in ((Generator(cfg), ck.generator), (LearnedIK(cfg), ck.ik)):
        assert {k: v.shape for k, v in fresh.state_dict().items()} == {
            k: v.shape for k, v in shipped.state_dict().items()}
    assert {k: getattr(ck.config, k) for k in CAPACITY["shipped"]} == CAPACITY["shipped"]
    assert {k: getattr(ModelConfig(), k) for k in CAPACITY["default"]} == CAPACITY["default"]


def test_capacity_presets_up_to_the_papers_network(batch):
    from model.config import CAPACITY

    sizes = {}
    for name in ("default", "medium", "paper"):
        cfg = ModelConfig()
        cfg.override([f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}" for k, v in CAPACITY[name].items()])
        gen = Generator(cfg)
        sizes[name] = sum(p.numel() for p in gen.parameters())
        q = torch.from_numpy(batch["q_sparse"][:2])
        out = gen(q, torch.from_numpy(batch["d"][:2]), torch.from_numpy(batch["s"][:2]))
        assert out.shape == (2, 64, 21, 8) and torch.isfinite(out).all()
    assert CAPACITY["paper"] == {"enc_channels": (16, 32, 64), "kernel_size": 15, "fine_kernel_size": 15}
    assert sizes["default"] < sizes["medium"] < sizes["paper"]
