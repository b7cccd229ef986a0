"""What the scan and object paths both use: the config and command-line options, point I/O,
geometry, neighbours, sampling and thinning, outliers, timing, the networks' building blocks, the
paper's voxel-band seeds (`voxel_seeds`) and per-seed projector (`projector`), and where numba
caches the kernels (`kernel_cache`). Imports neither pipeline.method.scan nor pipeline.method.objects.
"""
