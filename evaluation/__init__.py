"""Metrics, sweeps and plots; kept out of the nodes."""
