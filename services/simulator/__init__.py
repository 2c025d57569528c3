"""Simulator service: a PyBullet A1 trotting over patches of varied friction, stiffness and look."""
