"""The TacGraph estimator: its config, the per-particle factor graph and the particle schedule."""
