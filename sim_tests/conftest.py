import pytest

from pbd_robot.testing import waypoint_trajectory
from pbd_robot.kinematics import load_robot


@pytest.fixture(scope="session")
def model():
    return load_robot("ur5e")


@pytest.fixture(scope="session")
def short_traj(model):
    """A valid ~2 s trajectory of joint moves (ur5e, 500 Hz)."""
    return waypoint_trajectory(model, 2.0, seed=3)


from sim_obstacles import box_on_path  # noqa: E402,F401  (moved; kept importable from here)


# the UR controller stand-in's fixture (sim_tests/ur_fixtures.py, used by test_ur_controller.py)
from ur_fixtures import ur_standin  # noqa: E402,F401
