"""Section IV of Wen & Murphy (1991): impedance control (4.1) and force compensation (4.2).

- ``laws``: the desired-impedance trajectory generator and the compensation, as pure
  functions. Their claims are judged in ``rig/judging/claims.py`` (the IV rows) against
  Section III's theory (``section3.theory``), which they reduce to at steady state.
"""
