"""PAC-Net, its ablations and the paper's metrics; meets the rest of the project only through the dataset files.

``build_model(name, **options)`` (``pacnet``, ``cnet``, ``pnet``, ``cnn``), ``online(net)`` and
``resnet18/resnet34/resnet50(num_outputs=...)`` and ``convert_official(state_dict)`` / ``to_official(net)``
(the authors' parameter layout, :mod:`model.official`) are the API; every model's one recurrence is
``net.forward_chunk(frames, state)`` with a :class:`TrackState` (:mod:`model.tracking`); metrics in
:mod:`model.metrics`.
"""

from model.ablations import CNet, CNNBaseline, OnlineCNet, OnlineCNN, OnlinePNet, PNet
from model.metrics import aggregate, clip_metrics, format_table
from model.official import convert_official, to_official
from model.pacnet import OnlinePACNet, PACNet, PACNetConfig
from model.registry import MODEL_NAMES, build_model, load_pretrained_backbones, online
from model.resnet import load_backbone_weights, resnet18, resnet34, resnet50
from model.tracking import OnlineModel, TrackingModel, TrackState

__all__ = ["MODEL_NAMES", "CNNBaseline", "CNet", "OnlineCNN", "OnlineCNet", "OnlineModel", "OnlinePACNet",
           "OnlinePNet", "PACNet", "PACNetConfig", "PNet", "TrackState", "TrackingModel", "aggregate", "build_model",
           "clip_metrics", "convert_official", "format_table", "load_backbone_weights", "load_pretrained_backbones",
           "online", "resnet18", "resnet34", "resnet50", "to_official"]
