"""The CMR model: encoder, heads, learned mean shape and keypoint assignment."""

from .camera_head import CAMERA_HEADS, CameraHead, CameraHeadOutput, fit_anchors
from .net import (CMRNet, Encoder, MeshTopology, ModelConfig, ModelOutput,
                  ShapePredictor, TextureFlowPredictor, mirror_uv_half, sample_texture_from_flow)
from .load import LoadedModel, load_model
from .resnet import (IMAGENET_MEAN, IMAGENET_STD, BackboneLoad, ResNet18Trunk, load_backbone_weights,
                     trunk_output_size)

__all__ = ["CAMERA_HEADS", "CameraHead", "CameraHeadOutput", "fit_anchors", "CMRNet", "Encoder", "MeshTopology", "ModelConfig", "ModelOutput",
           "ShapePredictor", "TextureFlowPredictor", "mirror_uv_half", "sample_texture_from_flow",
           "IMAGENET_MEAN", "IMAGENET_STD", "BackboneLoad", "ResNet18Trunk", "load_backbone_weights",
           "trunk_output_size", "LoadedModel", "load_model"]
