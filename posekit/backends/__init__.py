"""Detector backends behind :class:`posekit.detection.Backend`: one module per library."""
