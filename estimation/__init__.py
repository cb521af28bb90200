"""Estimation on arrays and meshes: SE(3) helpers now; TacGraph, baselines and metrics later.

Imports neither pybullet nor gymnasium, so it runs on logged real-robot data too.
"""
