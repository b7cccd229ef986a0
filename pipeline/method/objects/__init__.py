"""The object path: a point cloud of one object in, exactly floor(r * n) points on its surface out.

Entry point `upsample.upsample`; the "graph" method's kNN-graph seeds and networks (`net`), its
numba kernels (`kernels`) and the benchmark's training-free baselines (`baselines`). The "paper"
method's parts (voxel-band seeds, per-seed networks) are shared with the scan path and live in
pipeline.method.common. Imports pipeline.method.common, never pipeline.method.scan.
"""
