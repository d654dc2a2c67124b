"""BVH reader on real files and malformed input."""
from __future__ import annotations

import gzip

import numpy as np
import pytest

from tracker_daemon.kinematics import quat
from tracker_daemon.motion.bvh import BVHError, parse_bvh, read_bvh, write_bvh


def test_reads_real_gzip_file(walk_file):
    m = read_bvh(walk_file)
    assert m.names[0] == "joint_Root" and "Hips" in m.names and len(m.names) == 22
    assert np.isclose(m.frame_time, 1 / 30, atol=1e-4)
    assert m.rotations.shape == (m.n_frames, 22, 4)
    assert np.allclose(np.linalg.norm(m.rotations, axis=-1), 1.0)
    # The Hips carry the translation; other position channels equal the offsets.
    hips = m.index("Hips")
    assert np.ptp(m.positions[:, hips, 2]) > 10.0  # walks some distance (cm)
    assert np.abs(m.positions[:, 2:] - m.offsets[2:]).max() < 1e-3


def test_plain_and_gzip_agree(walk_file, tmp_path):
    plain = tmp_path / "walk.bvh"
    plain.write_bytes(gzip.decompress(walk_file.read_bytes()))
    a, b = read_bvh(walk_file), read_bvh(plain)
    assert np.array_equal(a.rotations, b.rotations)


def test_euler_order_matches_channels():
    text = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Child
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.0166667
1 2 3 90 0 0 0 90 0
"""
    m = parse_bvh(text)
    assert np.allclose(m.positions[0, 0], [1, 2, 3])
    # Root: Zrotation 90 -> x axis maps onto y.
    assert np.allclose(quat.rotate(m.rotations[0, 0], np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-9)
    # Child: Yrotation 90 (order X Y Z) -> z axis maps onto x.
    assert np.allclose(quat.rotate(m.rotations[0, 1], np.array([0, 0, 1.0])), [1, 0, 0], atol=1e-9)
    assert 1 in m.end_sites


def test_write_then_read_round_trip(walk_file, tmp_path):
    m = read_bvh(walk_file)
    out = tmp_path / "copy.bvh"
    write_bvh(out, m.names, m.parents, m.offsets, m.rotations, m.positions[:, 0], m.frame_time)
    back = read_bvh(out)
    assert back.names == m.names
    assert np.degrees(quat.angle_between(back.rotations, m.rotations)).max() < 1e-3


GOOD_HEADER = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  End Site
  {
    OFFSET 0 1 0
  }
}
MOTION
"""


@pytest.mark.parametrize(
    "text, where, what",
    [
        (GOOD_HEADER + "Frames: 3\nFrame Time: 0.03\n0 0 0 0 0 0\n0 0 0 0 0 0\n", ":15", "truncated"),
        (GOOD_HEADER + "Frames: 1\nFrame Time: 0.03\n0 0 0 0 0\n", ":14", "has 5 values, expected 6"),
        (GOOD_HEADER + "Frames: 1\nFrame Time: 0.03\n0 0 x 0 0 0\n", ":14", "non-number 'x'"),
        (GOOD_HEADER + "Frames: many\nFrame Time: 0.03\n", ":12", "bad frame count"),
        (GOOD_HEADER + "Frames: 0\nFrame Time: 0.03\n", ":12", "no frames"),
        (GOOD_HEADER.replace("OFFSET 0 0 0", "OFFSET 0 0"), ":4", "OFFSET needs 3 numbers"),
        (GOOD_HEADER.replace("CHANNELS 6", "CHANNELS 5"), ":5", "CHANNELS says 5 but lists 6"),
        (GOOD_HEADER.replace("Zrotation", "Wrotation"), ":5", "unknown channel"),
        ("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n", ":4", "unexpected end of file"),
        ("hello\n", ":1", "expected HIERARCHY"),
    ],
)
def test_malformed_input_names_file_and_line(tmp_path, text, where, what):
    bad = tmp_path / "bad.bvh"
    bad.write_text(text)
    with pytest.raises(BVHError) as e:
        read_bvh(bad)
    msg = str(e.value)
    assert msg.startswith(f"{bad}{where}:"), msg
    assert what in msg


def test_truncated_gzip_is_a_clear_error(walk_file, tmp_path):
    bad = tmp_path / "cut.bvh.gz"
    bad.write_bytes(walk_file.read_bytes()[:2000])
    with pytest.raises(BVHError, match=str(bad)):
        read_bvh(bad)


def test_rotation_orders_per_joint_and_a_second_root():
    """Joints with different channel orders each get their own Euler order (the reader converts
    them per order, all joints at once); a second ROOT is read as a second skeleton."""
    text = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT A
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    JOINT B
    {
      OFFSET 0 10 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 5 0
      }
    }
  }
}
ROOT Prop
{
  OFFSET 1 0 0
  CHANNELS 6 Xposition Yposition Zposition Yrotation Zrotation Xrotation
  End Site
  {
    OFFSET 0 1 0
  }
}
MOTION
Frames: 2
Frame Time: 0.0083333
1 2 3 10 20 30 40 50 60 70 80 90 4 5 6 11 12 13
0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 -5 -6 -7
"""
    m = parse_bvh(text)
    assert m.names == ["Hips", "A", "B", "Prop"] and list(m.parents) == [-1, 0, 1, -1]
    assert m.fps == 120.0
    vals = np.array([[1, 2, 3, 10, 20, 30, 40, 50, 60, 70, 80, 90, 4, 5, 6, 11, 12, 13],
                     [0] * 15 + [-5, -6, -7]], dtype=float)
    for j, (cols, order) in enumerate(((slice(3, 6), "zxy"), (slice(6, 9), "xyz"), (slice(9, 12), "zxy"),
                                        (slice(15, 18), "yzx"))):
        assert np.allclose(m.rotations[:, j], quat.from_euler(vals[:, cols], order), atol=1e-12)
    assert np.allclose(m.positions[0, 3], [4, 5, 6]) and np.allclose(m.positions[1, 3], [0, 0, 0])


def test_a_utf8_bom_is_read(tmp_path):
    """Windows tools write a byte order mark before HIERARCHY."""
    text = GOOD_HEADER + "Frames: 1\nFrame Time: 0.03\n0 0 0 0 0 0\n"
    plain, bom = tmp_path / "plain.bvh", tmp_path / "bom.bvh"
    plain.write_text(text)
    bom.write_bytes(b"\xef\xbb\xbf" + text.encode())
    a, b = read_bvh(plain), read_bvh(bom)
    assert b.names == a.names == ["Hips"] and np.array_equal(a.rotations, b.rotations)
