"""The learned UniV2X modules, run on numpy (``nets``), trained on torch (``trainable``), and their shipped weights."""
