"""Geometry: homographies, pinhole cameras with depth, rigid motions and pose errors (numpy/OpenCV)."""
