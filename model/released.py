"""Map the authors' released D2HC-RMVSNet state dict onto ``DHRMVSNet(model_released)``.

The released key layout (REFERENCE §2) differs from ours only by module names; an optional
``module.`` prefix (DataParallel) is stripped. One table of name prefixes serves both ways.
"""

from __future__ import annotations

import torch

# (released prefix, our prefix); the first match wins, so longer prefixes come first.
_PREFIXES: tuple[tuple[str, str], ...] = (
    ("feature.conv.", "features.head."),
    ("feature.", "features."),
    ("cost_regularization.cell_list.", "regularizer.cells."),
    ("cost_regularization.deconv_0.", "regularizer.up_quarter."),
    ("cost_regularization.deconv_1.", "regularizer.up_half."),
    ("cost_regularization.conv_0.", "regularizer.to_logit."),
    ("gatenet.", "cost.gate.layers."),
)


def _rename(key: str, pairs) -> str | None:
    for src, dst in pairs:
        if key.startswith(src):
            return dst + key[len(src):]
    return None


def released_key_to_ours(key: str) -> str:
    """Our parameter name for a released key; KeyError for keys the released model never had."""
    ours = _rename(key.removeprefix("module."), _PREFIXES)
    if ours is None:
        raise KeyError(f"unexpected key {key!r} in a released D2HC-RMVSNet state dict")
    return ours


def convert_released_state_dict(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename every key of a released state dict (with or without ``module.``) to ours.

    Keys under a known prefix that our model lacks are caught by ``load_state_dict``.
    """
    return {released_key_to_ours(k): v for k, v in state.items()}


def ours_to_released_key(key: str) -> str:
    """Inverse of ``released_key_to_ours`` (used to write fixtures in the released layout)."""
    released = _rename(key, [(dst, src) for src, dst in _PREFIXES])
    if released is None:
        raise KeyError(f"{key!r} has no counterpart in the released layout")
    return released
