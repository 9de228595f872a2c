"""Tensor ops shared by the networks, the losses and the in-the-wild fitting: softmax splatting
(``splatting``), bilinear sampling at pixel coordinates (``sampling``), the working precision
(``precision``), the feature maps' memory layout (``layout``)."""
