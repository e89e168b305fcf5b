"""References: the paper's schedule (34), the experiment's circle, the figure-eight, CSV
profiles."""

import math

import numpy as np
import pytest

from adp_service.core import (
    FigureEight,
    PiecewiseReference,
    ProfileError,
    Segment,
    paper_exp_reference,
    paper_sim_reference,
    parse_profile_csv,
)

PI = math.pi
A = 5 * PI + 15  # end of the first turn
B = 5 * PI + 30  # end of the second straight
UP = math.inf


def _paper_sim_by_hand(t):
    """Section IV-A's reference integrated by hand: straight, half circle, straight, turn
    (R = 1.5 m)."""
    if t <= 15:
        return -2.0 + 0.3 * t, -1.5, 0.0
    if t <= A:
        th = 0.2 * (t - 15)
        return 2.5 + 1.5 * math.sin(th), 0.0 - 1.5 * math.cos(th), th
    if t <= B:
        return 2.5 - 0.3 * (t - A), 1.5, PI
    th = PI + 0.2 * (t - B)
    return -2.0 + 1.5 * math.sin(th), 0.0 - 1.5 * math.cos(th), th


@pytest.mark.parametrize(
    "t, w",
    [
        (0.0, 0.0),
        (7.0, 0.0),
        (15.0, 0.0),  # (34): w_r = 0 for 0 <= t <= 15
        (math.nextafter(15.0, UP), 0.2),
        (15.0 + 1e-9, 0.2),
        (A, 0.2),  # 0.2 for 15 < t <= 5 pi + 15
        (math.nextafter(A, UP), 0.0),
        (B, 0.0),  # 0 for 5 pi + 15 < t <= 5 pi + 30
        (math.nextafter(B, UP), 0.2),
        (60.0, 0.2),
    ],
)
def test_paper_sim_w_schedule_matches_34(t, w):
    r = paper_sim_reference().sample(t)
    assert r.w == w
    assert r.v == 0.3


def test_paper_sim_breakpoints():
    assert paper_sim_reference().breakpoints == pytest.approx((15.0, A, B), abs=0)


def test_paper_sim_pose_matches_hand_integration():
    ref = paper_sim_reference()
    for t in np.concatenate([np.linspace(0, 60, 241), [15.0, A, B, 60.0]]):
        r = ref.sample(float(t))
        np.testing.assert_allclose(
            r[:3], _paper_sim_by_hand(float(t)), atol=1e-12, err_msg=f"t={t}"
        )
    # Landmarks by hand: end of the first straight, top of the half circle, end of the second
    # straight.
    assert ref.sample(15.0)[:3] == pytest.approx((2.5, -1.5, 0.0), abs=1e-12)
    assert ref.sample(A)[:3] == pytest.approx((2.5, 1.5, PI), abs=1e-12)
    assert ref.sample(B)[:3] == pytest.approx((-2.0, 1.5, PI), abs=1e-12)


@pytest.mark.parametrize("b", [15.0, A, B])
def test_paper_sim_pose_is_continuous_at_breakpoints(b):
    ref = paper_sim_reference()
    for eps in (1e-6, 1e-9):
        lo, hi = ref.sample(b - eps), ref.sample(b + eps)
        # |dpose| <= v * 2 eps in position and w_max * 2 eps in heading, plus rounding.
        assert math.hypot(hi.x - lo.x, hi.y - lo.y) <= 0.3 * 2 * eps * (1 + 1e-6) + 1e-14
        assert abs(hi.theta - lo.theta) <= 0.2 * 2 * eps + 1e-14
    at, after = ref.sample(b), ref.sample(math.nextafter(b, UP))
    assert after[:3] == pytest.approx(at[:3], abs=1e-13)


def test_paper_exp_reference_is_the_075m_circle():
    ref = paper_exp_reference()
    assert ref.breakpoints == ()
    for t in np.linspace(0, 60, 601):
        r = ref.sample(float(t))
        assert math.hypot(r.x - 0.75, r.y) == pytest.approx(0.75, abs=1e-12), t
        assert r.theta == pytest.approx(PI / 2 + 0.4 * t, abs=1e-12)
        # Heading is tangent, counter-clockwise: position = centre + R (sin th, -cos th).
        assert (r.x, r.y) == pytest.approx(
            (0.75 + 0.75 * math.sin(r.theta), -0.75 * math.cos(r.theta)), abs=1e-12
        )
        assert (r.v, r.w) == (0.3, 0.4)
    assert ref.sample(0.0)[:3] == (1.5, 0.0, PI / 2)


def test_piecewise_reference_validates_segments():
    with pytest.raises(ValueError):
        PiecewiseReference((0, 0, 0), [])
    with pytest.raises(ValueError):
        PiecewiseReference((0, 0, 0), [Segment(2.0, 0.1, 0.0), Segment(2.0, 0.1, 0.1)])
    with pytest.raises(ValueError):
        PiecewiseReference((0, 0, 0), [Segment(0.0, 0.1, 0.0)])
    # After the last segment the last velocities are held.
    r = PiecewiseReference((0, 0, 0), [Segment(1.0, 0.5, 0.0)]).sample(3.0)
    assert (r.x, r.y, r.v, r.w) == pytest.approx((1.5, 0.0, 0.5, 0.0), abs=1e-15)


# --------------------------------------------------------------------------- figure-eight


@pytest.mark.parametrize("a, period, center", [(1.0, 40.0, (0.0, 0.0)), (0.6, 25.0, (1.0, -2.0))])
def test_figure_eight_velocities_match_finite_differences(a, period, center):
    f = FigureEight(a, period, center)
    h = 1e-5
    for t in np.linspace(0, period, 97):
        t = float(t)
        m, p, r = f.sample(t - h), f.sample(t + h), f.sample(t)
        xd, yd = (p.x - m.x) / (2 * h), (p.y - m.y) / (2 * h)
        thd = math.remainder(p.theta - m.theta, 2 * PI) / (2 * h)
        assert xd == pytest.approx(r.v * math.cos(r.theta), abs=1e-8), t
        assert yd == pytest.approx(r.v * math.sin(r.theta), abs=1e-8), t
        assert thd == pytest.approx(r.w, abs=1e-7), t
        assert r.v > 0


def test_figure_eight_is_a_lemniscate_of_gerono_and_periodic():
    a, cx, cy = 0.8, 0.5, -0.25
    f = FigureEight(a, 30.0, (cx, cy))
    for t in np.linspace(0, 30, 61):
        r = f.sample(float(t))
        X, Y = r.x - cx, r.y - cy
        assert X**4 == pytest.approx(a * a * (X * X - Y * Y), abs=1e-12)
        r2 = f.sample(float(t) + 30.0)
        assert r2[:2] == pytest.approx(r[:2], abs=1e-12)
        assert math.remainder(r2.theta - r.theta, 2 * PI) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError):
        FigureEight(0.0)
    with pytest.raises(ValueError):
        FigureEight(1.0, -1.0)


# --------------------------------------------------------------------------- CSV profiles


def _circle_rows(dt=0.1, T=60.0):
    ref = paper_exp_reference()
    ts = np.arange(0.0, T + dt / 2, dt)
    return ts, [ref.sample(float(t)) for t in ts]


def _csv(header, rows):
    return header + "\n" + "\n".join(",".join(repr(float(c)) for c in r) for r in rows) + "\n"


def test_profile_round_trip_with_all_columns():
    dt = 0.1
    ts, rs = _circle_rows(dt)
    prof = parse_profile_csv(_csv("t,x,y,theta,v,w", [(t, *r) for t, r in zip(ts, rs)]))
    ref = paper_exp_reference()
    sagitta = 0.75 * (1 - math.cos(0.4 * dt / 2))  # chord-to-arc distance of linear interpolation
    for t in np.concatenate([ts[:-1], ts[:-1] + dt / 2, ts[:-1] + dt / 3]):
        got, want = prof.sample(float(t)), ref.sample(float(t))
        assert math.hypot(got.x - want.x, got.y - want.y) <= sagitta * 1.001 + 1e-12, t
        assert got.theta == pytest.approx(want.theta, abs=1e-9)  # theta is linear in t: exact
        assert (got.v, got.w) == pytest.approx((0.3, 0.4), abs=1e-12)
    mid = prof.sample(ts[10] + dt / 2)
    want = ref.sample(ts[10] + dt / 2)
    assert math.hypot(mid.x - want.x, mid.y - want.y) == pytest.approx(sagitta, rel=1e-3)


def test_profile_derives_missing_columns_from_the_path():
    dt = 0.1
    ts, rs = _circle_rows(dt)
    prof = parse_profile_csv(_csv("t,x,y", [(t, r.x, r.y) for t, r in zip(ts, rs)]))
    ref = paper_exp_reference()
    for t in ts[:-2]:
        got, want = prof.sample(float(t)), ref.sample(float(t))
        assert (got.x, got.y) == pytest.approx((want.x, want.y), abs=1e-12)
        # The forward chord of a circle points along the tangent at the chord's midpoint:
        # theta leads by w dt / 2; its length is 2 R sin(w dt / 2).
        assert got.theta - want.theta == pytest.approx(0.4 * dt / 2, abs=1e-9)
        assert got.v == pytest.approx(2 * 0.75 * math.sin(0.4 * dt / 2) / dt, rel=1e-9)
        assert got.w == pytest.approx(0.4, rel=1e-7)


def test_profile_holds_first_row_before_and_stops_after():
    prof = parse_profile_csv("t,x,y,theta,v,w\n1,0,0,0,0.2,0.1\n2,0.2,0,0.1,0.2,0.1\n")
    assert tuple(prof.sample(0.0)) == (0.0, 0.0, 0.0, 0.2, 0.1)
    after = prof.sample(5.0)
    assert tuple(after) == (0.2, 0.0, 0.1, 0.0, 0.0)


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("", "empty"),
        ("t,x\n0,0\n1,1\n", "header must name columns t, x, y"),
        ("time,x,y\n0,0,0\n1,1,0\n", "header must name columns t, x, y"),
        ("t,x,y,z\n0,0,0,0\n1,1,0,0\n", "unknown column.*z"),
        ("t,x,y\n0,0,0\n", "at least two rows"),
        ("t,x,y\n0,0,0\n1,1\n", "^line 3: expected 3 values, got 2"),
        ("t,x,y\n0,0,0\n1,abc,0\n", "^line 3: not a number"),
        ("t,x,y\n0,0,0\n1,nan,0\n", "^line 3: non-finite"),
        ("t,x,y\n0,0,0\n1,1,0\n2,inf,0\n", "^line 4: non-finite"),
        ("t,x,y\n0,0,0\n1,1,0\n1,2,0\n", "^line 4: time stamps must be strictly increasing"),
        (
            "t,x,y\n0,0,0\n1,1,0\n0.5,2,0\n3,3,0\n",
            "^line 4: time stamps must be strictly increasing",
        ),
        ("t,x,y\n0,0,0\n1,1,0\n2,2,0\n3,3,0\n3,4,0\n", "^line 6: time stamps"),
    ],
    ids=[
        "empty",
        "no-y",
        "no-t",
        "unknown-col",
        "one-row",
        "short-row",
        "not-number",
        "nan",
        "inf",
        "equal-t",
        "decreasing-t",
        "equal-t-late",
    ],
)
def test_profile_rejects_bad_input_naming_the_line(text, pattern):
    with pytest.raises(ProfileError, match=pattern):
        parse_profile_csv(text)


@pytest.mark.parametrize(
    "text, pattern",
    [
        ("# exported by a tool\nt,x,y\n0,0,0\n1,abc,0\n", "^line 4: not a number"),
        ("t,x,y\n0,0,0\n\n1,nan,0\n", "^line 4: non-finite"),
        (
            "# comment\nt,x,y\n0,0,0\n1,1,0\n1,2,0\n",
            "^line 5: time stamps must be strictly increasing",
        ),
        ("t,x,y\n0,0,0\n# a comment between rows\n1,1,0\n0.5,2,0\n", "^line 5: time stamps"),
    ],
    ids=["comment-first", "blank-line", "comment-then-bad-t", "comment-between-rows"],
)
def test_profile_line_numbers_count_comment_and_blank_lines(text, pattern):
    """The line named in the error must be the line of the file.

    FAILS on the current core: parse_profile_csv drops comment and blank rows
    first and then numbers what is left, so every line after a comment or a
    blank line is reported too early (reference.py, parse_profile_csv).
    """
    with pytest.raises(ProfileError, match=pattern):
        parse_profile_csv(text)
