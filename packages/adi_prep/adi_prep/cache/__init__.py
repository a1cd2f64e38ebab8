"""Cache: HDF5 training caches (write, resume, read, inspect) and the source (adi_prep.sources) / road benchmark /
Cityscapes -> cache pipeline.  The layout itself is ``adi_prep.cache_format``.

The parent process builds one small, picklable ``jobs.FrameJob`` per frame (the source reader's keys, transforms
into frame t, calibration, the reader itself); ``compute.compute_frame`` turns a job into a
``writer.FrameRecord`` (in the parent, or in a worker process with ``workers > 1``: ``runner``); only the parent
writes the cache (``writer.CacheWriter``).

Missing and corrupt scans: by default the first unreadable scan stops the run with its path and problem.
``skip_bad``: a frame whose own scan (or image) cannot be read is reported and left out; an unreadable earlier
scan t-k is replaced by the nearest readable scan after it (the start-of-drive rule).

Modules: ``writer`` (CacheWriter, FrameRecord, CacheError: the resumable writer), ``lock``, ``reader`` (read_frame,
cache_params, cache_length), ``inspect`` (describe_cache, for `adi-prep inspect`), ``export`` (false-colour PNGs),
``jobs`` (PrepConfig, FrameCalib, FrameJob, RunSummary, parse_shard), ``compute`` (compute_frame, JobCompute),
``runner`` (the write loop of every cache command and the one process pool: run_frames, fill_cache, computed),
``source_run`` (run_source: any adi_prep.sources input -> a cache), ``frame_set`` (run_frame_set: a set of
independent frames, e.g. a road benchmark split -> a cache), ``cityscapes``, ``allocator``, ``chunk_codec``. Import
names from the module that defines them.
"""
