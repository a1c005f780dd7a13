"""Benchmarks, measured side by side in one run and printed as ratios (`passive-rl bench`):
`bench.sim` (physics and tick loops), `bench.learner` (the update against its matmul limit),
`bench.train` (collection, learner and training end to end), `bench.deploy` (the real-time
serve/control pair), and `bench.estimate` (an experiment's wall time from measured rates).

The layer above `training`: benchmarks drive the production packages; nothing in them imports
a benchmark.
"""
