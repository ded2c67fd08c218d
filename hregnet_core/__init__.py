"""hregnet_core: HRegNet LiDAR registration (Lu et al., ICCV 2021), with no ROS dependency.

Public API: ``HRegNet`` (the network), ``Registrar`` (preprocess + cached features +
registration), ``ScanFeatures``, ``Registration``, ``weighted_kabsch``.
"""
# first: it sets the OpenMP wait policy before PyTorch's OpenMP runtime loads
import hregnet_core.threads  # noqa: F401, I001
from hregnet_core.kabsch import weighted_kabsch
from hregnet_core.network import HRegNet
from hregnet_core.registrar import Registrar, Registration, ScanFeatures

__all__ = ["HRegNet", "Registrar", "Registration", "ScanFeatures", "weighted_kabsch"]
