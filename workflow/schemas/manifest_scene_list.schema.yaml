$schema: "https://json-schema.org/draft/2020-12/schema"
title: scene list (data_manifests/kitti_*_scenes.txt, one drive name per line)
description: >
  The parsed lines of a scene list: KITTI raw drive folder names, unique, in file order.
type: array
minItems: 1
uniqueItems: true
items:
  type: string
  pattern: "^20[0-9]{2}_[0-9]{2}_[0-9]{2}_drive_[0-9]{4}_sync$"
