"""udp-edge: full-body pose from six IMU + UWB tags with Ultra Diffusion Poser, on a CPU.

The public API is what this module exports (``__all__``, listed in README "API"); the submodules are the
implementation and may change. Units: metres, seconds, radians (degrees only where a name says so); world
frame: right-handed, y up (:mod:`udp_edge.frames`); tags in the order lw, rw, lk, rk, head, root.
"""
from . import frames
from .bvh import write_bvh
from .calibration import Calibration, LiveCalibration, calibrate
from .demo import SAMPLE_MOTION
from .ingest import Ingest, ReplaySource, SerialSource, Source, UdpSource
from .metrics import pose_metrics
from .motion import Motion, index_fps, load_motion, save_motion
from .outputs import BvhWriter, JsonlWriter, NpzWriter, VmcSender, VrchatSender
from .placement import DEFAULT_PLACEMENT, Placement
from .pose import Pose, PoseSequence, Quality
from .pose_model import PoseModel
from .poser import Poser, SensorFrame
from .procedural import generate
from .recording import CaptureReader, write_simulated_capture
from .simulator import SimConfig, simulate_bytes
from .skeleton import JOINT_NAMES, Skeleton, forward_kinematics
from .stream import StreamConfig, run_stream, run_streams
from .synthesis import SensorSequence, synthesize

__version__ = "0.2.0"
__all__ = [
    # estimation
    "Poser", "PoseModel", "SensorFrame", "Pose", "PoseSequence", "Quality",
    # motion and bodies
    "Motion", "load_motion", "save_motion", "index_fps", "write_bvh", "Skeleton", "forward_kinematics", "JOINT_NAMES",
    "Placement", "DEFAULT_PLACEMENT", "frames",
    # tags: live input, recordings, simulation, calibration
    "Ingest", "Source", "SerialSource", "UdpSource", "ReplaySource", "CaptureReader", "write_simulated_capture",
    "SimConfig", "simulate_bytes", "synthesize", "SensorSequence", "generate", "SAMPLE_MOTION", "Calibration", "LiveCalibration",
    "calibrate",
    # outputs and streaming
    "JsonlWriter", "NpzWriter", "BvhWriter", "VmcSender", "VrchatSender", "StreamConfig", "run_stream", "run_streams",
    # evaluation
    "pose_metrics",
    "__version__",
]
