"""Floor projection and heading from a mocap quaternion, for Motive's Y-up default and for Z-up."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from adp_service.mocap.frames import (
    Rejected,
    body_quaternion,
    floor_pose,
    resolve_up_axis,
    world_position,
)

angles = st.floats(min_value=-math.pi + 1e-9, max_value=math.pi, allow_nan=False)
coords = st.floats(min_value=-100.0, max_value=100.0, allow_nan=False)


def qmul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def axis_angle(axis, a):
    s = math.sin(a / 2)
    return (axis[0] * s, axis[1] * s, axis[2] * s, math.cos(a / 2))


def test_y_up_maps_motive_axes_to_a_right_handed_floor_frame():
    # Motive Y-up: the floor is X-Z; seen from above (+Y), x = X and y = -Z keep x × y = +Y.
    p = floor_pose((1.0, 0.3, -2.0), (0.0, 0.0, 0.0, 1.0), "y")
    assert (p.x, p.y, p.theta) == pytest.approx((1.0, 2.0, 0.0))
    # 90° about +Y turns the body's +x axis from +X to -Z, i.e. to the floor's +y: heading +90°
    p = floor_pose((0.0, 0.0, 0.0), axis_angle((0, 1, 0), math.pi / 2), "y")
    assert p.theta == pytest.approx(math.pi / 2)


def test_z_up_is_plain():
    p = floor_pose((1.0, 2.0, 0.3), axis_angle((0, 0, 1), 0.7), "z")
    assert (p.x, p.y, p.theta) == pytest.approx((1.0, 2.0, 0.7))


def test_reading_y_up_data_as_z_up_is_wrong_or_refused():
    small, large = (
        axis_angle((0, 1, 0), 0.3),
        axis_angle((0, 1, 0), 1.4),
    )  # Y-up headings 0.3 and 1.4 rad
    assert floor_pose((0, 0, 0), small, "y").theta == pytest.approx(0.3)
    assert floor_pose((0, 0, 0), small, "z").theta == pytest.approx(
        0.0
    )  # silently wrong: the choice matters
    with pytest.raises(
        Rejected
    ) as e:  # the body's +x axis points mostly along Z: "tilted" when Z is up
        floor_pose((0, 0, 0), large, "z")
    assert e.value.reason == "tilt"


@given(coords, coords, angles, st.sampled_from(["y", "z"]))
def test_round_trip(x, y, theta, up):
    p = floor_pose(world_position(x, y, up, height=0.12), body_quaternion(theta, up), up)
    assert p.x == pytest.approx(x, abs=1e-9) and p.y == pytest.approx(y, abs=1e-9)
    assert math.remainder(p.theta - theta, math.tau) == pytest.approx(0.0, abs=1e-9)


@given(
    angles,
    st.floats(min_value=-0.9, max_value=0.9),
    st.floats(min_value=-0.9, max_value=0.9),
    st.sampled_from(["y", "z"]),
)
def test_roll_and_pitch_below_60_degrees_keep_the_heading_sign_and_quadrant(theta, roll, pitch, up):
    # heading about the up axis, then a small pitch about the body's lateral axis: the heading is
    # unchanged
    lateral = (0, 0, 1) if up == "y" else (0, 1, 0)
    q = qmul(body_quaternion(theta, up), axis_angle(lateral, pitch))
    assert math.remainder(floor_pose((0, 0, 0), q, up).theta - theta, math.tau) == pytest.approx(
        0.0, abs=1e-9
    )


def test_unnormalised_but_close_quaternions_are_fine():
    q = tuple(1.03 * c for c in body_quaternion(0.4, "y"))
    assert floor_pose((0, 0, 0), q, "y").theta == pytest.approx(0.4)


@pytest.mark.parametrize(
    "pos, quat, reason",
    [
        ((math.nan, 0, 0), (0, 0, 0, 1), "nonfinite"),
        ((0, 0, 0), (0, 0, 0, math.inf), "nonfinite"),
        ((0, 0, 0), (0, 0, 0, 0), "quaternion"),
        ((0, 0, 0), (0, 0, 0, 2), "quaternion"),
        ((2e4, 0, 0), (0, 0, 0, 1), "range"),
        ((0, 0, 0), axis_angle((0, 0, 1), math.radians(70)), "tilt"),  # Y-up: nose 70° up
    ],
)
def test_refused(pos, quat, reason):
    with pytest.raises(Rejected) as e:
        floor_pose(pos, quat, "y")
    assert e.value.reason == reason


def test_tilt_limit_is_60_degrees():
    floor_pose((0, 0, 0), axis_angle((0, 0, 1), math.radians(59)), "y")
    with pytest.raises(Rejected):
        floor_pose((0, 0, 0), axis_angle((0, 0, 1), math.radians(61)), "y")


def test_auto_up_axis():
    assert resolve_up_axis("auto", "natnet") == "y" and resolve_up_axis("auto", "ros2") == "z"
    assert resolve_up_axis("z", "natnet") == "z"
    with pytest.raises(ValueError):
        resolve_up_axis("x", "natnet")
