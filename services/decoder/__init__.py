"""Physical decoder: per-foot friction and stiffness from proprioception and height samples."""
