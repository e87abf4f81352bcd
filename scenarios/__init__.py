"""Scenes: the DAIR-V2X / V2X-Seq-SPD format, synthetic scenes in it, calibration and the pose chain."""
