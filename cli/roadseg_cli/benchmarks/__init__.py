"""Benchmarks of every stage (`make bench`); they may use the synthetic world, the stages never import them."""
