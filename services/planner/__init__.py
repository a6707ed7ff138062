"""Planning stages: the pybullet world a scene instantiates (sim), task specification
(taskspec), TAMP source demonstrations (tamp) and MimicGen-style augmentation (augment). Heavy
dependencies (pybullet, torch) are imported inside the modules that use them, never here."""
