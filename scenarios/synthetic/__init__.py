"""Synthetic scenes written in the V2X-Seq-SPD format: a pure function of (scene, seed)."""
