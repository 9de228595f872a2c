"""Inference on monocular image sequences and videos (``mmsf infer``): ``sources`` (frames, intrinsics,
network resolution), ``predictors`` (stream / window mode), ``engine`` (the overlapped pipeline),
``predictions_h5`` (the HDF5 writer and reader), ``motion`` (camera motion and object motion of each
time step)."""
