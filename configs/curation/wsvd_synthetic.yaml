# Curation thresholds for the tiny synthetic stereo videos of `mmsf synth-wsvd` (2 x 96x64 views);
# every other key keeps the default of mmsf.data.wsvd.filters.CurationConfig (meant for web videos).
min_width: 64
min_height: 40
