"""Losses of mmsf: pure functions of tensors (paper §3.3 and supplementary; released losses.py).

* ``census``: occlusion-aware and standard ternary census photometric losses;
* ``photometric``: brightness + SSIM (ablation);
* ``smoothness``: edge-aware second-order smoothness;
* ``occlusion``: disocclusion (splatting) and forward-backward consistency masks;
* ``warp``: backward-warping helpers;
* ``selfsup``: the self-supervised loss and its config;
* ``finetune``: the semi-supervised fine-tuning loss.
"""

from mmsf.losses.selfsup import RELEASED_SELFSUP_LOSS, SelfSupLossConfig, max_balance, selfsup_loss
from mmsf.losses.supervised import FinetuneLossConfig, finetune_loss

__all__ = ["RELEASED_SELFSUP_LOSS", "FinetuneLossConfig", "SelfSupLossConfig", "finetune_loss", "max_balance",
           "selfsup_loss"]
