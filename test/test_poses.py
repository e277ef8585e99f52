"""par4_ros.poses: the one reading of every incoming pose, against the quaternion table."""
import math

import pytest

from quaternion_cases import QUATERNIONS, matrix_yaw

from par4_ros.codes import Code
from par4_ros.poses import PoseRules, pose_to_x, quaternion_yaw, wrap_angle, yaw_quaternion


@pytest.mark.parametrize("label, quaternion, code", QUATERNIONS, ids=[row[0] for row in QUATERNIONS])
def test_every_quaternion_of_the_table(label, quaternion, code):
    X, got, message = pose_to_x(0.1, -0.05, -0.9, *quaternion)
    assert got == Code[code], (label, message)
    if code == "SUCCESS":
        assert message == ""
        assert X[:3] == (0.1, -0.05, -0.9)
        assert -math.pi < X[3] <= math.pi
        # independent of the sign and of the rounding: the rotation matrix's yaw
        assert X[3] == pytest.approx(matrix_yaw(quaternion), abs=2e-4 if "tilt" in label else 1e-12)
    else:
        assert X is None and message
    if code == "INVALID_INPUT" and "norm" in label:
        norm = math.sqrt(sum(v * v for v in quaternion))
        assert f"norm {norm:.9g}" in message and "0.001" in message
    if code == "TILTED_ORIENTATION":
        assert " rad" in message and "tolerance 0.001 rad" in message


def test_the_reported_tilt_is_the_angle_between_the_z_axes():
    _, code, message = quaternion_yaw(*[math.sin(0.1), 0.0, 0.0, math.cos(0.1)])  # 0.2 rad about x
    assert code == Code.TILTED_ORIENTATION and "by 0.2 rad" in message


def test_tolerances_are_settable():
    hand_typed = (0.0, 0.0, 0.1494, 0.9888)  # norm 1.0000229
    assert quaternion_yaw(*hand_typed, PoseRules(norm_tolerance=1e-6))[1] == Code.INVALID_INPUT
    assert quaternion_yaw(*hand_typed, PoseRules(norm_tolerance=1e-4))[1] == Code.SUCCESS
    tilted = (math.sin(0.01), 0.0, 0.0, math.cos(0.01))  # 0.02 rad
    assert quaternion_yaw(*tilted)[1] == Code.TILTED_ORIENTATION
    yaw, code, _ = quaternion_yaw(*tilted, PoseRules(tilt_tolerance=0.05))
    assert code == Code.SUCCESS and yaw == 0.0
    for bad in (-1e-3, 1.0, math.nan, "0.1"):
        with pytest.raises(ValueError):
            PoseRules(norm_tolerance=bad)


def test_position_nan_and_infinity_are_refused():
    for position in ((math.nan, 0, -0.9), (0, math.inf, -0.9), (0, 0, -math.inf)):
        X, code, message = pose_to_x(*position, 0.0, 0.0, 0.0, 1.0)
        assert X is None and code == Code.INVALID_INPUT and "position" in message


def test_wrap_angle_and_yaw_quaternion_round_trip():
    assert wrap_angle(-math.pi) == math.pi and wrap_angle(math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi) and wrap_angle(-5.98) == pytest.approx(2 * math.pi - 5.98)
    for phi in (-math.pi + 1e-9, -1.0, 0.0, 0.3, math.pi):
        yaw, code, _ = quaternion_yaw(*yaw_quaternion(phi))
        assert code == Code.SUCCESS and yaw == pytest.approx(phi, abs=1e-12)


def test_a_clients_long_text_is_cut_where_an_answer_repeats_it():
    """A 10,000-character frame_id came back in a 10 kB message (and log line), 4 names of 10,000
    characters in a 40 kB one: what an answer repeats of the client's text is cut, with its length."""
    from par4_ros.poses import ECHO_LIMIT, frame_problem

    message = frame_problem("x" * 10000, "par4_base")
    assert len(message) < ECHO_LIMIT + 100 and "(10000 characters)" in message and "par4_base" in message
    assert frame_problem("world", "par4_base") == "unknown frame_id 'world' (only 'par4_base' or empty)"
