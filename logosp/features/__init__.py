"""2D features for 3D points: pixel encoders and their projection onto point clouds."""

from logosp.features.dinov2 import DINOv2Encoder, DINOv2ViT, load_dinov2, preprocess
from logosp.features.encoders import HandcraftedEncoder, PixelEncoder, to_image_tensor
from logosp.features.extract import (
    SceneFeatures,
    dataset_settings,
    extract_scene_features,
    make_encoder,
)
from logosp.features.projection import (
    ProjectionResult,
    project_colors,
    project_features,
    visibility,
)

__all__ = [
    "DINOv2Encoder",
    "DINOv2ViT",
    "HandcraftedEncoder",
    "PixelEncoder",
    "ProjectionResult",
    "SceneFeatures",
    "dataset_settings",
    "extract_scene_features",
    "load_dinov2",
    "make_encoder",
    "preprocess",
    "project_colors",
    "project_features",
    "to_image_tensor",
    "visibility",
]
