"""The learned UniV2X modules (torch) and their shipped weights."""
