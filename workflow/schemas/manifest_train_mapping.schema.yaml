$schema: "https://json-schema.org/draft/2020-12/schema"
title: KITTI devkit train_mapping.txt (data_manifests/train_mapping.txt)
description: >
  Line i (0-based) belongs to KITTI 2015 training image %06d_10; it is either empty (the sequence is
  not in the public raw data) or `<date> <date>_drive_<NNNN>_sync <frame:010d>`.
type: array
minItems: 200
maxItems: 200
items:
  type: string
  pattern: "^(|20[0-9]{2}_[0-9]{2}_[0-9]{2} 20[0-9]{2}_[0-9]{2}_[0-9]{2}_drive_[0-9]{4}_sync [0-9]{10})$"
