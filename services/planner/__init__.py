"""Planning-side stages: robot models, assets, the pybullet world, task specification, TAMP,
augmentation. Heavy dependencies (pybullet, torch) are imported inside the modules that use
them, never here."""
