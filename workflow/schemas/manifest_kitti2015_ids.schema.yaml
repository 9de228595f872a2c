$schema: "https://json-schema.org/draft/2020-12/schema"
title: KITTI Scene Flow 2015 id list (data_manifests/kitti2015_val_ids.txt, one integer per line)
type: array
minItems: 1
uniqueItems: true
items:
  type: integer
  minimum: 0
  maximum: 199
