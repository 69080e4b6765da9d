"""Shared test set-up: localhost-only ROS discovery and a private domain id for every process started."""

import os
import random

import pytest

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(50, 200)))
os.environ.setdefault("MPLBACKEND", "Agg")
# One intra-op thread per process: the ROS tests run several processes at once, and torch/OpenMP threads
# that busy-wait for a core held by another process slow training down by orders of magnitude (measured).
os.environ["OMP_NUM_THREADS"] = "1"

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = os.path.join(ROOT, "examples", "models")


@pytest.fixture
def models_dir():
    return MODELS
