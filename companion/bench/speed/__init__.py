"""Timing scripts of each part, run as ``python -m companion.bench.speed.<name>``.

Not imported by the product: each prints its own numbers (docs/performance.md records them).
"""
