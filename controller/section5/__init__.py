"""Section V of Wen & Murphy (1991): force control along the surface normal.

- ``laws``: the selection (5.6)-(5.7), impedance force control (5.13), direct force
  feedback (5.20) and integral force feedback (5.22), as pure functions;
- ``theory``: the 1-D force loop's stability, continuous (Routh-Hurwitz, the paper's
  thresholds) and sampled (the rig's dt and delay).
"""
