"""Gaussian-splat training of a reconstruction: settings (params), losses, density control,
the trainer and its COLMAP-model input (colmap_data), seeded from SfM points (init)."""

from services.reconstruction.splat.params import SplatTrainParams
from services.reconstruction.splat.trainer import SplatTrainResult, save_splats, train_from_colmap

__all__ = ["SplatTrainParams", "SplatTrainResult", "save_splats", "train_from_colmap"]
