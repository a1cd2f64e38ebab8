"""Test fixtures, not part of the pipeline: an analytic KITTI-format drive (fakedrive) and a motion simulator
with exact IMU truth (simulate). Only tests and benchmarks import this package."""
