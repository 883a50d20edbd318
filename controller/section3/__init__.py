"""Section III of Wen & Murphy (1991): position control under an external force.

- ``laws``: joint PD (3.3a), task PD (3.3b) and the hybrid law (3.10), as pure functions;
  (3.3b)'s Cartesian wrench, which the task-space laws of Sections IV and V track with.
- ``theory``: what the section predicts of them: the steady states (3.5), (3.9b), (3.10),
  the bound (3.11) for a time-varying force, the closed loop's poles, continuous and sampled.
"""
