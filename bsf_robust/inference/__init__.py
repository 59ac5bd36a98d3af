"""The inference layer (SPEC sections 4, 6 and 7): priors, least squares, the PyMC
calibration, posterior draws as parameter vectors, global sensitivity (SALib) and the
plausibility checks against the literature. Builds on the model layer only."""
