$schema: "https://json-schema.org/draft/2020-12/schema"
title: archive manifest (data_manifests/*_archives.tsv, one object per data row)
description: >
  A tab-separated archive list with the header `name<TAB>url<TAB>size<TAB>sha256`, parsed into one
  object per row (all values strings). `size` (bytes) and `sha256` are empty where not published;
  the download stage records the sha256 of the first verified download and enforces it afterwards.
type: array
minItems: 1
items:
  type: object
  additionalProperties: false
  required: [name, url, size, sha256]
  properties:
    name:
      type: string
      pattern: "^[A-Za-z0-9_.-]+\\.zip$"
    url:
      type: string
      pattern: "^(https?|file)://[^\\s]+$"
    size:
      type: string
      pattern: "^([0-9]+)?$"
    sha256:
      type: string
      pattern: "^([0-9a-f]{64})?$"
