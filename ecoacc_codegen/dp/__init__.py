"""Dynamic programming: DP-Backward value table, DP-Forward I/II, oracle DP (paper section V-A).

- :mod:`.grid`: uniform axes and interpolation; :mod:`.markov`: front-speed chain.
- :mod:`.moves`: stage cost of a move (next speed as input); :mod:`.engine` and
  :mod:`.kernels`: value iteration and backward induction.
- :mod:`.table`: the DP-Backward artefact; :mod:`.policies`: DP-I, DP-II;
  :mod:`.oracle`: the full-preview bound.
"""
