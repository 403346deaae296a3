"""In-plane rotation: of a pair of images (the estimate) and of a whole collection (orient)."""
