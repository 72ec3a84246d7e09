"""Training (the ``train`` extra, torch): fit, export and verify prediction models, and the
thesis' architecture search. Inference (:mod:`companion.model`) never imports this package."""
