"""The upsampling method, by path: `scan` (LiDAR scans), `objects` (object point clouds) and
`common` (what both use). Neither path imports the other (scripts/check_imports.py)."""
