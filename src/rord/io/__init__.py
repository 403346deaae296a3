"""File formats, each in one place: images and image lists, camera + depth, homographies, ``.npz``
features, HDF5 feature/match stores, PLY clouds, pair lists, trajectories."""
