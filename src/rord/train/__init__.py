"""Training: the RoRD recipe (self-supervised homography pairs, D2-Net loss, frozen backbone)."""
