"""A PI force law along the surface normal, as a forcerig law of a user's own."""

from pi_force.law import PIForce, PIForceParams

__all__ = ["PIForce", "PIForceParams"]
