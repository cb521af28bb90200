"""Geometry the estimators share: SE(3) poses, signed distance fields, the pose metrics."""
