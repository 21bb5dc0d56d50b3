"""udp-edge: full-body pose from six IMU + UWB tags with Ultra Diffusion Poser, on a CPU."""
from .motion import Motion, load_motion, save_motion
from .placement import DEFAULT_PLACEMENT, Placement
from .pose import Pose, PoseSequence, Quality
from .poser import Poser, SensorFrame
from .skeleton import Skeleton, forward_kinematics

__version__ = "0.1.0"
__all__ = ["Motion", "load_motion", "save_motion", "Placement", "DEFAULT_PLACEMENT", "Skeleton",
           "forward_kinematics", "Poser", "Pose", "PoseSequence", "Quality", "SensorFrame", "__version__"]
