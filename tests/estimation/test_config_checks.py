"""Every config refuses bad values where it is built, naming the class, field and value."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from estimation.config_checks import check_fields
from estimation.interface import Observation
from estimation.tacgraph.config import RelinearizeThreshold, TacGraphConfig
from estimation.tacgraph.estimator import TacGraph
from estimation.tactile.networks import DepthUNetConfig, MarkerNetConfig
from tacgraph_gym.sim.camera import CameraConfig
from tacgraph_gym.sim.grasp_sampler import GripperConfig
from tacgraph_gym.sim.grasp_spring import ElasticGraspConfig
from tacgraph_gym.sim.insertion import InsertionConfig
from tacgraph_gym.sim.world import MotionConfig, WorldConfig

#: (config class, field, bad value, words the message must hold)
BAD = [
    (WorldConfig, "time_step_s", 0.0, "must be > 0"),
    (WorldConfig, "time_step_s", -1e-3, "must be > 0"),
    (WorldConfig, "time_step_s", math.nan, "must be finite"),
    (WorldConfig, "time_step_s", 0.5, "at most 0.01"),
    (WorldConfig, "friction", -1.0, "must be >= 0"),
    (WorldConfig, "vision", "no", "must be True or False"),
    (WorldConfig, "object", 42, "must be a string or a path"),
    (WorldConfig, "motion", "fast", "must be a MotionConfig"),
    (MotionConfig, "slow_speed_m_s", 0.0, "must be > 0"),
    (MotionConfig, "max_settle_steps", 2.5, "must be an integer"),
    (InsertionConfig, "force_limit_n", math.inf, "must be finite"),
    (InsertionConfig, "speed_m_s", True, "must be a number"),
    (CameraConfig, "dropout", 1.5, "must lie in [0, 1]"),
    (CameraConfig, "resolution_px", (240,), "must have 2 entries"),
    (CameraConfig, "near_m", 5.0, "below far_m"),
    (GripperConfig, "squeeze_range_m", (0.002, 0.001), "low <= high"),
    (GripperConfig, "pad_size_m", (0.018, -0.024), "must be > 0"),
    (ElasticGraspConfig, "stiffness_n_per_m", (1.0, "a", 1.0), "must be a number"),
    (TacGraphConfig, "point_sigma_m", -1e-3, "must be > 0"),
    (TacGraphConfig, "force_sigma_n", math.nan, "must be finite"),
    (TacGraphConfig, "rest_prior_sigma", (1.0, 0.0), "must be > 0"),
    (TacGraphConfig, "step_control", "yes", "must be True or False"),
    (RelinearizeThreshold, "force_n", 0.0, "must be > 0"),
    (DepthUNetConfig, "channels", (16, 0, 64), "must be > 0"),
    (MarkerNetConfig, "grid", (7.5, 9), "must be an integer"),
]


@pytest.mark.parametrize(("cls", "name", "value", "words"), BAD)
def test_a_bad_field_is_refused_by_name(cls, name, value, words):
    with pytest.raises(ValueError) as error:
        cls(**{name: value})
    message = str(error.value)
    assert words in message and f"{cls.__name__}.{name}" in message


@pytest.mark.parametrize(
    "cls",
    [WorldConfig, MotionConfig, InsertionConfig, CameraConfig, GripperConfig,
     ElasticGraspConfig, TacGraphConfig, RelinearizeThreshold, DepthUNetConfig,
     MarkerNetConfig],
)  # fmt: skip
def test_the_defaults_pass_and_lists_become_tuples(cls):
    config = cls()
    tuples = [f.name for f in dataclasses.fields(cls) if isinstance(getattr(config, f.name), tuple)]
    if tuples:
        name = tuples[0]
        rebuilt = dataclasses.replace(config, **{name: list(getattr(config, name))})
        assert getattr(rebuilt, name) == getattr(config, name)
        assert isinstance(getattr(rebuilt, name), tuple)


def test_numbers_of_numpy_types_are_accepted_as_python_ones():
    config = WorldConfig(time_step_s=np.float32(1e-3), friction=np.int64(0))
    assert type(config.time_step_s) is float and config.friction == 0.0


def test_the_checker_handles_optional_fields():
    @dataclasses.dataclass(frozen=True)
    class Example:
        path: str | None = None
        size: int = 1

        def __post_init__(self):
            check_fields(self, positive=("size",))

    assert Example().path is None and Example(path="a").path == "a"
    with pytest.raises(ValueError, match=r"Example\.path must be a string, got 3"):
        Example(path=3)  # type: ignore[arg-type]


def test_an_estimator_config_of_the_wrong_type_is_named():
    with pytest.raises(ValueError, match="must be a TacGraphConfig"):
        TacGraph(config={"particles": 4})  # type: ignore[arg-type]


def test_an_observation_needs_a_real_contact_flag():
    eye = np.eye(4)
    fields = dict(world_T_gripper=eye, points_gripper=np.zeros((0, 3)), in_hand_T=eye,
                  grasp_wrench=np.zeros(6), gripper_gap_m=0.02)  # fmt: skip
    Observation(**fields, in_contact=np.bool_(True))
    with pytest.raises(ValueError, match="in_contact must be True or False"):
        Observation(**fields, in_contact="no")
