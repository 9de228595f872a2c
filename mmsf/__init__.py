"""mmsf: multi-frame self-supervised monocular scene flow (Hur & Roth, CVPR 2021)."""

__version__ = "0.1.0"
