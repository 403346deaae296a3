"""Feature and match stores over many images (one process or Dask), resumable part by part."""
