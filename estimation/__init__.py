"""Estimation on arrays and meshes: TacGraph, the baselines, the tactile models, the metrics.

Imports neither pybullet nor gymnasium, so it runs on logged real-robot data too.
"""
