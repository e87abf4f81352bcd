"""Training of the learned UniV2X modules from synthetic scenes (``python -m training``)."""
