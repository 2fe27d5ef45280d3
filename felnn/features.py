"""The 43 nonlinear subsystems of Table 1 (Miyamoto et al. 1988), as batched torch code.

The inputs are the desired trajectory; the subsystems are grouped per joint
(17 / 16 / 10) in the paper's order. docs/reference.md, section 1, describes it.
"""

from __future__ import annotations

import torch

__all__ = ["DEFAULT_SIGN_WIDTH", "TABLE1_SIZES", "smooth_sign", "table1_features", "table1_names"]

#: Width v_s of the smooth Coulomb sign tanh(qd / v_s) (rad/s). The basis is chosen from
#: the form of the dynamics equation, as in the paper; this is the basis' own default.
DEFAULT_SIGN_WIDTH = 0.05

#: Subsystems per joint.
TABLE1_SIZES = (17, 16, 10)

_NAMES = (
    (
        "dd1", "S2*S23*dd1", "S2^2*dd1", "S23^2*dd1", "C2*dd2", "C23*dd2", "C23*dd3",
        "S2*C2*d1*d2", "S2*C23*d1*d2", "S23*C2*d1*d2", "S2*C23*d1*d3", "S23*C23*d1*d2",
        "S23*C23*d1*d3", "-S2*d2^2", "-S23*(d2+d3)^2", "d1", "sig(d1)",
    ),
    (
        "C2*dd1", "C23*dd1", "dd2", "C3*dd2", "C3*dd3", "dd3", "-S2*C2*d1^2",
        "-S23*C23*d1^2", "-S2*C23*d1^2", "-S23*C2*d1^2", "-S3*d2*d3", "-S3*d3^2", "d2",
        "sig(d2)", "-S2", "-S23",
    ),
    ("C23*dd1", "dd2", "C3*dd2", "dd3", "-S23*C23*d1^2", "-S2*C23*d1^2", "S3*d2^2", "d3", "sig(d3)", "-S23"),
)  # fmt: skip


def table1_names() -> tuple[tuple[str, ...], ...]:
    """Human-readable names of the 43 subsystems, per joint, in Table 1 order."""
    return _NAMES


def smooth_sign(v: torch.Tensor, width: float = DEFAULT_SIGN_WIDTH) -> torch.Tensor:
    """tanh(v / width): a smooth sign for Coulomb friction. Shape preserved."""
    return torch.tanh(v / width)


def _check(name: str, x: torch.Tensor) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.shape[-1:] != (3,):
        raise ValueError(f"{name} must have shape (..., 3), got {tuple(x.shape)}")


def table1_features(
    q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, sign_width: float = DEFAULT_SIGN_WIDTH
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The 43 subsystem outputs of Table 1.

    Args:
        q: Joint angles (rad), shape (..., 3); theta_2 measured from the vertical.
        qd: Joint velocities (rad/s), shape (..., 3).
        qdd: Joint accelerations (rad/s^2), shape (..., 3).
        sign_width: Width of the smooth sign used for Coulomb friction (rad/s).

    Returns:
        Three tensors of shapes (..., 17), (..., 16) and (..., 10), in the dtype of q.
        Joint j's voltage is ``features[j] @ w_j``.
    """
    for name, x in (("q", q), ("qd", qd), ("qdd", qdd)):
        _check(name, x)
    if not sign_width > 0.0:
        raise ValueError(f"sign_width must be positive, got {sign_width!r}")
    q, qd, qdd = torch.broadcast_tensors(q, qd, qdd)
    _, q2, q3 = q.unbind(-1)
    d1, d2, d3 = qd.unbind(-1)
    a1, a2, a3 = qdd.unbind(-1)
    s2, c2 = torch.sin(q2), torch.cos(q2)
    s3, c3 = torch.sin(q3), torch.cos(q3)
    s23, c23 = torch.sin(q2 + q3), torch.cos(q2 + q3)
    d1d2, d1d3, d1sq = d1 * d2, d1 * d3, d1 * d1
    sig = smooth_sign(qd, sign_width).unbind(-1)
    f1 = torch.stack(
        [
            a1, s2 * s23 * a1, s2 * s2 * a1, s23 * s23 * a1, c2 * a2, c23 * a2, c23 * a3,
            s2 * c2 * d1d2, s2 * c23 * d1d2, s23 * c2 * d1d2, s2 * c23 * d1d3, s23 * c23 * d1d2,
            s23 * c23 * d1d3, -s2 * d2 * d2, -s23 * (d2 + d3) ** 2, d1, sig[0],
        ],
        dim=-1,
    )  # fmt: skip
    f2 = torch.stack(
        [
            c2 * a1, c23 * a1, a2, c3 * a2, c3 * a3, a3, -s2 * c2 * d1sq, -s23 * c23 * d1sq,
            -s2 * c23 * d1sq, -s23 * c2 * d1sq, -s3 * d2 * d3, -s3 * d3 * d3, d2, sig[1], -s2, -s23,
        ],
        dim=-1,
    )  # fmt: skip
    f3 = torch.stack(
        [c23 * a1, a2, c3 * a2, a3, -s23 * c23 * d1sq, -s2 * c23 * d1sq, s3 * d2 * d2, d3, sig[2], -s23],
        dim=-1,
    )
    return f1, f2, f3
