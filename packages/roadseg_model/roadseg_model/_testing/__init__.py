"""Test fixtures, not part of the model package: toy caches in the cache format (toy_cache). Only tests and
benchmarks import this package."""
