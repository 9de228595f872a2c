"""Curation of WSVD-style stereo web videos into training shards (``mmsf curate-wsvd``): clip lists and
frame sources (``sources``), quality filters (``filters``), the curation itself (``curate``) and its
report (``report``)."""
