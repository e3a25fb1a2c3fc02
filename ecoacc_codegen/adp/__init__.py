"""ADP (paper section V-B): value network fitted to the DP table, ONNX artefact, ADP-Forward.

- :mod:`.network`: the torch MLP and its masked training.
- :mod:`.onnx_model`: export with the normalisation folded in, validation, numpy evaluator.
- :mod:`.artifact`: train / find the model for a DP table.
- :mod:`.controller`: the N-step look-ahead with a bounded coarse-to-fine optimiser.
- :mod:`.nlp`: the CasADi/IPOPT reference the bounded optimiser is checked against.
"""
