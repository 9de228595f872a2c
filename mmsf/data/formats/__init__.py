"""What the datasets look like on disk: KITTI raw (calibration, drives, images; OXTS GPS/IMU packets
and camera poses), KITTI Scene Flow 2015 (GT PNG encodings, ids, folders) and the scene-level train /
validation split."""
