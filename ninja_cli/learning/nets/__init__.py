"""torch networks of the learning half: the U-Net state estimator and the cutting policy."""
