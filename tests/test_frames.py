"""Frame maths: the 2-D rc-frame vectors, the 3-D rotation and the angle helpers agree with each other."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from collector.frames import (
    body_axes,
    body_to_room_rotation,
    body_vector_to_room,
    camera_position,
    pitch_roll_of_rotation,
    room_vector_to_body,
    wrap_deg,
    yaw_of_rotation,
)

angles = st.floats(-179.0, 179.0)


def test_yaw_is_clockwise_from_room_x():
    forward, right = body_axes(90.0)
    assert forward == pytest.approx([0.0, -1.0]) and right == pytest.approx([-1.0, 0.0])
    assert body_to_room_rotation(90.0) @ [1.0, 0.0, 0.0] == pytest.approx([0.0, -1.0, 0.0], abs=1e-12)


@given(angles, st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_rc_vectors_match_the_rotation_and_invert(yaw, right, forward):
    r = body_to_room_rotation(yaw)
    room = r @ [forward, -right, 0.0]  # body y is left
    assert body_vector_to_room(right, forward, yaw) == pytest.approx(tuple(room[:2]), abs=1e-12)
    f, rt = body_axes(yaw)
    assert forward * f + right * rt == pytest.approx(room[:2], abs=1e-12)
    assert room_vector_to_body(*room[:2], yaw) == pytest.approx((right, forward), abs=1e-12)


@given(angles, st.floats(-60.0, 60.0), st.floats(-60.0, 60.0))
def test_angles_come_back_out_of_the_rotation(yaw, pitch, roll):
    r = body_to_room_rotation(yaw, pitch, roll)
    assert r @ r.T == pytest.approx(np.eye(3), abs=1e-12)
    assert yaw_of_rotation(r) == pytest.approx(yaw, abs=1e-9)
    assert pitch_roll_of_rotation(r) == pytest.approx((pitch, roll), abs=1e-9)


def test_wrap_and_camera_offset():
    assert wrap_deg(180.0) == -180.0 and wrap_deg(-190.0) == pytest.approx(170.0)
    assert wrap_deg(np.array([359.0, -361.0])) == pytest.approx([-1.0, -1.0])
    # A camera 3 cm ahead of the body centre, drone facing room -y (yaw 90).
    assert camera_position((1.0, 2.0, 1.5), 90.0, camera_offset=(0.03, 0.0, 0.0)) == pytest.approx([1.0, 1.97, 1.5])
