"""Pose smoothing: an adaptive low-pass on the network's local rotations, before the reach step.

Asked about motion it has not seen, the network's body wobbles a little from frame to frame
(shoulders, spine, the elbows' and knees' swivel): on slow motion that made the learned chain
jitter 10-15 % more than analytic IK (issue 13). Each joint's rotation moves from where the
filter had it towards the network's by ``alpha``: ``min_alpha`` while the joint is still,
rising linearly to 1 (the network's own rotation, no lag) at a change of ``open_chord`` (the
quaternion chord |q - prev|, about 5.7 degrees per frame at 0.05, 340 degrees/s at 60 Hz): the
One Euro filter's idea, a cutoff that opens with speed (Casiez, Roussel and Vogel, CHI 2012).
The reach step runs after it, so the hands, feet and head still land exactly on their devices;
what the filter steadies is the body between them.

``smoothing`` (the user's knob, ``sparseposer-daemon run --smoothing S``) is ``1 - min_alpha``:
0 is off, 0.5 the default. The hips (the root, row 0) are filtered harder: their rotation carries
both legs' roots and the spine, so its wobble moves the hip joints sideways, about 10 cm from the
pelvis, and a nearly straight leg's knee jerks with them (in the IK engine the hips follow the
devices alone). Their ``min_alpha`` is the others' squared (``ROOT_POWER``: 0.25 at the default,
1 when off), and they pass unfiltered from twice the chord (``ROOT_OPEN_CHORD``). The tick graph carries the same arithmetic (``export/tick_graph.py``,
``SmoothGraph``, float32); this numpy version is its reference (tests/test_smoothing.py) and the
mocap evaluation's.
"""
from __future__ import annotations

import numpy as np

DEFAULT_SMOOTHING = 0.5  # 1 - min_alpha: chosen on synthesized logs of training styles (model/README.md)
OPEN_CHORD = 0.05  # |q - prev| at which a joint passes unfiltered
# the hips: chosen on synthesized logs of training styles, 21 Dec 2026 (benchmarks/e2e.md): jitter -1.4 %
ROOT_POWER = 2.0  # their min alpha is the others' to this power (a power: smoothing 0 stays off)
ROOT_OPEN_CHORD = 0.1


def chain_smoothing(reach: bool, smoothing: float = DEFAULT_SMOOTHING) -> float:
    """The smoothing a chain runs with: ``smoothing`` with the reach step, none without it (``--reach off``
    is the paper's chain, the learned IK's pose as it is)."""
    return float(smoothing) if reach else 0.0


def min_alpha(smoothing: float) -> float:
    """The filter's alpha for a still joint from the user's ``smoothing`` in [0, 1)."""
    s = float(smoothing)
    if not 0.0 <= s < 1.0:
        raise ValueError(f"smoothing must be in [0, 1) (0: off), got {smoothing}")
    return 1.0 - s


def joint_filter(n_joints: int, alpha_min: float, open_chord: float = OPEN_CHORD, root_power: float = ROOT_POWER,
                 root_open_chord: float = ROOT_OPEN_CHORD) -> tuple[np.ndarray, np.ndarray]:
    """Per joint (n,), the filter's min alpha and open chord: ``alpha_min`` and ``open_chord``, the
    root's (row 0) ``alpha_min ** root_power`` and ``root_open_chord``."""
    alpha = np.full(n_joints, float(alpha_min))
    chord = np.full(n_joints, float(open_chord))
    alpha[0] = float(alpha_min) ** float(root_power)
    chord[0] = float(root_open_chord)
    return alpha, chord


def smooth(prev: np.ndarray | None, local: np.ndarray, alpha_min: float,
           open_chord: float = OPEN_CHORD, root_power: float = ROOT_POWER,
           root_open_chord: float = ROOT_OPEN_CHORD) -> np.ndarray:
    """Local rotations (J, 4): ``local`` filtered from ``prev`` (the filter's last output; None: the
    first frame, passed through). ``alpha_min`` 1 passes ``local`` through unchanged."""
    local = np.asarray(local, dtype=float)
    if prev is None or alpha_min >= 1.0:
        return local.copy()
    prev = np.asarray(prev, dtype=float)
    a, c = joint_filter(len(local), alpha_min, open_chord, root_power, root_open_chord)
    q = local * np.where(np.sum(local * prev, axis=-1) < 0.0, -1.0, 1.0)[:, None]  # prev's hemisphere
    chord = np.linalg.norm(q - prev, axis=-1)
    alpha = np.clip(a + (1.0 - a) * chord / c, a, 1.0)
    out = prev + alpha[:, None] * (q - prev)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)
