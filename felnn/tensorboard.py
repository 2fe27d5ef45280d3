"""What a run writes to TensorBoard, in one place: tags, units and names.

Scalars per repetition, in three groups that sort in reading order (``tracking/``
first): the tracking error as RMS in mrad per joint (an MSE of 1e-5 rad^2 would show as
0 in TensorBoard's tables; 3.2 mrad does not), the voltages as RMS in V, and the
weights, named by their subsystem (``weights/joint2/05_C23_dd2``).
"""

from __future__ import annotations

import math
import re

__all__ = ["log_repetition", "weight_tags"]

_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]")


def _clean(name: str) -> str:
    """A subsystem formula as a tag component: ``S2^2*dd1`` -> ``S2^2_dd1`` without the
    characters TensorBoard would replace with a warning."""
    return _UNSAFE.sub("_", name.replace("^", "pow")).strip("_") or "w"


def weight_tags(names) -> list[list[str]]:
    """Per joint, the tag of each weight: ``weights/joint{j}/{k:02d}_{subsystem}``."""
    return [
        [f"weights/joint{j + 1}/{k + 1:02d}_{_clean(str(name))}" for k, name in enumerate(row)]
        for j, row in enumerate(names)
    ]


def _rms(ms: float) -> float:
    return math.sqrt(ms) if ms >= 0 else float("nan")


def log_repetition(writer, rep: int, model, mse, ms_ff, ms_fb, ms_total, tags=None) -> None:
    """The scalars of one finished repetition.

    Args:
        writer: A ``torch.utils.tensorboard.SummaryWriter``.
        rep: Global repetition index (the step).
        model: The model (its weights are logged), or None.
        mse: Tracking mean square per joint (rad^2); ``ms_ff``, ``ms_fb``, ``ms_total``:
            the mean squares of V_i, V_f and V (V^2).
        tags: :func:`weight_tags` of a basis model (computed if not given).
    """
    n = len(mse)
    for j in range(n):
        writer.add_scalar(f"tracking/rms_error_mrad/joint{j + 1}", 1e3 * _rms(mse[j]), rep)
    writer.add_scalar("tracking/rms_error_mrad/mean", 1e3 * _rms(sum(mse) / n), rep)
    for label, values in (("feedforward", ms_ff), ("feedback", ms_fb), ("total", ms_total)):
        for j in range(n):
            writer.add_scalar(f"voltage/{label}_rms_V/joint{j + 1}", _rms(values[j]), rep)
        writer.add_scalar(f"voltage/{label}_rms_V/mean", _rms(sum(values) / n), rep)
    if model is None:
        return
    weights = getattr(model, "weights", None)
    basis = getattr(model, "basis", None)
    if weights is not None and basis is not None and hasattr(basis, "names"):
        for row, w in zip(tags or weight_tags(basis.names), weights, strict=True):
            for tag, v in zip(row, w.tolist(), strict=True):
                writer.add_scalar(tag, v, rep)
    else:
        for name, p in model.named_parameters():
            writer.add_scalar(f"weights/{name}/norm", p.detach().norm().item(), rep)
