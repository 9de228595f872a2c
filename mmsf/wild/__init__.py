"""Training in the wild (Multi-Mono-SF supplementary, "Self-Supervised Learning in the Wild"): the
convention camera (``camera``), the per-pair disparity scale (``pseudo_disparity``: pseudo disparity from
the network's stereo flow or block matching; ``scale_fit``: least squares, ratio and 1-D search) and the
calibration of the normalised disparity logit (``logit_calibration``). The normalisation layer itself is
part of the network (``mmsf.models.network``)."""
