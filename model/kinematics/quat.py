"""Unit quaternions in torch, (w, x, y, z) order, Hamilton product: the twin of
``tracker_daemon/kinematics/quat.py`` for the functions training and export need.

``mul_onnx`` and ``to_matrix_onnx`` are the same products written as an outer product
times a constant coefficient matrix: a handful of ONNX nodes each instead of ~30 scalar
Mul/Add/Slice nodes (the exported graphs use them; training uses the plain forms).
"""
from __future__ import annotations

import numpy as np
import torch


def mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def conj(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


# eps 1e-8 rather than numpy's 1e-12: float32 tensors; the shipped ONNX graphs hold this constant.
def normalize(q: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def from_rotvec(v: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) (axis times angle, radians) -> unit quaternions (..., 4)."""
    a = v.norm(dim=-1, keepdim=True)
    axis = v / a.clamp_min(1e-12)
    return normalize(torch.cat([torch.cos(0.5 * a), torch.sin(0.5 * a) * axis], dim=-1))


def rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * torch.cross(u, v, dim=-1)
    return v + w * t + torch.cross(u, t, dim=-1)


def to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) -> rotation matrices (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


# --------------------------------------------------------------------------- few-node (ONNX) forms


def _mul_coefficients() -> np.ndarray:
    """C (16, 4): mul(a, b)_i = sum_jk a_j b_k C[j*4 + k, i] (w x y z)."""
    e = np.eye(4)
    C = np.zeros((4, 4, 4))
    for j in range(4):
        for k in range(4):
            aw, ax, ay, az = e[j]
            bw, bx, by, bz = e[k]
            C[j, k] = [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                       aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw]
    return C.reshape(16, 4)


def _matrix_coefficients() -> tuple[np.ndarray, np.ndarray]:
    """(C (16, 9), bias (9,)): to_matrix(q).flatten = (q outer q) @ C + bias."""
    idx = {"w": 0, "x": 1, "y": 2, "z": 3}
    C = np.zeros((4, 4, 9))
    bias = np.array([1, 0, 0, 0, 1, 0, 0, 0, 1], dtype=float)
    terms = [  # per matrix entry: (coefficient, a, b) of its quadratic terms
        [(-2, "y", "y"), (-2, "z", "z")], [(2, "x", "y"), (-2, "w", "z")], [(2, "x", "z"), (2, "w", "y")],
        [(2, "x", "y"), (2, "w", "z")], [(-2, "x", "x"), (-2, "z", "z")], [(2, "y", "z"), (-2, "w", "x")],
        [(2, "x", "z"), (-2, "w", "y")], [(2, "y", "z"), (2, "w", "x")], [(-2, "x", "x"), (-2, "y", "y")],
    ]
    for m, tl in enumerate(terms):
        for c, a, b in tl:
            C[idx[a], idx[b], m] += c
    return C.reshape(16, 9), bias


_MUL = torch.as_tensor(_mul_coefficients(), dtype=torch.float32)
_MATRIX, _MATRIX_BIAS = (torch.as_tensor(x, dtype=torch.float32) for x in _matrix_coefficients())
_CONJ = torch.tensor([1.0, -1.0, -1.0, -1.0])


def _outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a.unsqueeze(-1) * b.unsqueeze(-2)).flatten(-2)


def mul_onnx(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """:func:`mul` as one outer product and one MatMul."""
    return torch.matmul(_outer(a, b), _MUL.to(a.dtype))


def conj_onnx(q: torch.Tensor) -> torch.Tensor:
    """:func:`conj` with a module-level constant (one Mul node)."""
    return q * _CONJ.to(q.dtype)


def to_matrix_onnx(q: torch.Tensor) -> torch.Tensor:
    """:func:`to_matrix` as one outer product, one MatMul and one Add."""
    m = torch.matmul(_outer(q, q), _MATRIX.to(q.dtype)) + _MATRIX_BIAS.to(q.dtype)
    return m.reshape(q.shape[:-1] + (3, 3))
