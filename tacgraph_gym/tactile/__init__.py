"""The GelSight-style pads: the renderer, the tactile sources (oracle, learned), training data."""
