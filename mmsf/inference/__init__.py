"""Inference on monocular image sequences and videos (``mmsf infer``)."""
