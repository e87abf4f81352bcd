"""Perception heads and the learned UniV2X modules."""
