"""PAC-Net and its trainer; meets the rest of the project only through the dataset files (contract).

``build_model(name, **options)`` and ``resnet18/resnet34/resnet50(num_outputs=...)`` are the API.
"""

from model.pacnet import OnlinePACNet, PACNet, PACNetConfig, build_model
from model.resnet import resnet18, resnet34, resnet50

__all__ = ["OnlinePACNet", "PACNet", "PACNetConfig", "build_model", "resnet18", "resnet34", "resnet50"]
