"""Cache: HDF5 training caches (write, resume, read, inspect).

Modules: ``writer`` (CacheWriter, FrameRecord, CacheError: the resumable writer of docs/architecture.md's
layout), ``reader`` (read_frame, cache_params, cache_length), ``inspect`` (describe_cache, for
`adi-prep inspect`), ``export`` (false-colour PNGs), ``pipeline`` (raw drive / road benchmark -> cache:
run_kitti, run_road, PrepConfig), (the test fixture ``adi_prep._testing.fakedrive`` writes an analytic KITTI-format
drive for tests and benchmarks).
"""
