"""Getting the data: archive manifests, the resumable verifying download (with its streaming half and the
zip CRC check), extraction into a KITTI raw tree, and validation of the drives a split needs."""
