"""The scan path: a LiDAR scan in (metres, sensor frame), r times its points out.

Entry point `upsample.upsample_scan`; the range image of the scan's rings (`rangeimage`), its
surface triangles and seeds (`seeds`), the encode-once networks (`net`) or the scene-context range
model (`context`), the sensor-grid seeding (`grid`), the paper's voxel seeding over patches
(`patches`, `merge`), the fused numba kernels (`kernels`) and the benchmark's training-free
baselines (`baselines`). Imports pipeline.method.common, never pipeline.method.objects.
"""
