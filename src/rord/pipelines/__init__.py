"""Pipelines over the layers below: two-image matching (as is, orthographic, RGB-D registration),
feature and match stores (single process or Dask), pair planning, COLMAP export."""
