"""Inference service: dense features, the visual network and its confidence, per camera frame."""
