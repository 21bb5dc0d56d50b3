import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("UDP_EDGE_SHARED", ROOT.parent / "shared"))
MOCAP = SHARED / "data" / "mocap"


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def random_rotations(rng, shape):
    from udp_edge.rotations import axis_angle_to_matrix

    v = rng.normal(size=tuple(shape) + (3,))
    v = v / np.linalg.norm(v, axis=-1, keepdims=True) * rng.uniform(0, np.pi, tuple(shape))[..., None]
    return axis_angle_to_matrix(v)
