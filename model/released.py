"""Map the authors' released D2HC-RMVSNet state dict onto ``DHRMVSNet(model_released)``.

The released key layout (REFERENCE §2) differs from ours only by module names; an optional
``module.`` prefix (DataParallel) is stripped.
"""

from __future__ import annotations

import re

import torch

# (released key pattern, our key template), tried in order.
_RENAMES: tuple[tuple[str, str], ...] = (
    (r"^feature\.conv\.(weight|bias)$", r"features.head.\1"),
    (r"^feature\.(conv\d_\d)\.(.*)$", r"features.\1.\2"),
    (r"^cost_regularization\.cell_list\.(\d)\.conv\.(weight|bias)$", r"regularizer.cells.\1.conv.\2"),
    (r"^cost_regularization\.deconv_0\.(conv|gn)\.(weight|bias)$", r"regularizer.up_quarter.\1.\2"),
    (r"^cost_regularization\.deconv_1\.(conv|gn)\.(weight|bias)$", r"regularizer.up_half.\1.\2"),
    (r"^cost_regularization\.conv_0\.(weight|bias)$", r"regularizer.to_logit.\1"),
    (r"^gatenet\.(.*)$", r"cost.gate.layers.\1"),
)


def released_key_to_ours(key: str) -> str:
    """Our parameter name for a released key; KeyError for keys the released model never had."""
    key = key.removeprefix("module.")
    for pattern, template in _RENAMES:
        if re.match(pattern, key):
            return re.sub(pattern, template, key)
    raise KeyError(f"unexpected key {key!r} in a released D2HC-RMVSNet state dict")


def convert_released_state_dict(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename every key of a released state dict (with or without ``module.``) to ours."""
    return {released_key_to_ours(k): v for k, v in state.items()}


def ours_to_released_key(key: str) -> str:
    """Inverse of ``released_key_to_ours`` (used to write fixtures in the released layout)."""
    inverse = (
        (r"^features\.head\.(weight|bias)$", r"feature.conv.\1"),
        (r"^features\.(conv\d_\d)\.(.*)$", r"feature.\1.\2"),
        (r"^regularizer\.cells\.(\d)\.conv\.(weight|bias)$", r"cost_regularization.cell_list.\1.conv.\2"),
        (r"^regularizer\.up_quarter\.(.*)$", r"cost_regularization.deconv_0.\1"),
        (r"^regularizer\.up_half\.(.*)$", r"cost_regularization.deconv_1.\1"),
        (r"^regularizer\.to_logit\.(.*)$", r"cost_regularization.conv_0.\1"),
        (r"^cost\.gate\.layers\.(.*)$", r"gatenet.\1"),
    )
    for pattern, template in inverse:
        if re.match(pattern, key):
            return re.sub(pattern, template, key)
    raise KeyError(f"{key!r} has no counterpart in the released layout")
