"""Pair matchers: two images in, raw correspondences out (rord models, LightGlue, LighterGlue,
guided matching), and their names (``specs.load_pair_matcher``)."""
