"""Helpers for tests, benchmarks and the demo: synthetic scenes with exact ground truth
(``rord.testing.scenes``) and image pairs with a known homography (``rord.testing.pairs``)."""
