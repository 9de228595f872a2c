"""The synthetic world, a data source beside the real downloads: drives rendered into exactly what KITTI
raw and KITTI 2015 ship (``scene``, ``render``, ``gps_imu`` for the OXTS packets, ``world``;
``mmsf synth``) and WSVD-style side-by-side stereo videos of it (``stereo_video``; ``mmsf synth-wsvd``)."""
