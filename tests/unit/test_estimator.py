"""Load-state estimator and cable state (onboard.core.estimator; docs/design.md §3, §6, §8)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from onboard.config import regular_team
from onboard.core import model
from onboard.core import quaternion as quat
from onboard.core.estimator import COUNTER_KEYS, LoadEstimate, LoadEstimator, cable_state
from onboard.core.mpc import LoadMeasurement, RobotMeasurement
from onboard.core.quaternion import log_map

#: UNIX epoch times, as on the wire: the fit must not lose precision on them.
T0 = 1.7e9
RATE_HZ = 120.0
LATENCY_S = 0.015
POSITION_NOISE_M = 0.0005  # SITL MoCap default (sitl.mocap.MocapConfig)
ORIENTATION_NOISE_RAD = 0.002  # idem, per axis of the body-frame rotation vector

U2 = np.array([1.0, 0.5, 0.0]) / np.linalg.norm([1.0, 0.5, 0.0])
Q0 = quat.from_euler(0.1, -0.05, 0.3)


def truth(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Smooth load motion with analytic twist: (p, q, v_world, ω_body) at T0 + t.

    p = c + v0 t + A sin(f t); q = Q0 ⊗ exp(a(t) z) ⊗ exp(b(t) u2), so
    ^L ω = R(exp(b u2))ᵀ z ȧ + u2 ḃ.
    """
    amp = np.array([0.3, 0.2, 0.05])
    freq = np.array([0.8, 0.6, 1.1])
    p = np.array([0.5, -0.2, 1.0]) + np.array([0.2, 0.0, 0.0]) * t + amp * np.sin(freq * t)
    v = np.array([0.2, 0.0, 0.0]) + amp * freq * np.cos(freq * t)
    a, a_dot = 0.4 * t + 0.3 * np.sin(1.3 * t), 0.4 + 0.39 * np.cos(1.3 * t)
    b, b_dot = 0.25 * np.sin(0.9 * t), 0.225 * np.cos(0.9 * t)
    qb = quat.exp_map(b * U2)
    q = quat.multiply(quat.multiply(Q0, quat.exp_map(a * np.array([0.0, 0.0, 1.0]))), qb)
    omega = quat.to_rotation_matrix(qb).T @ np.array([0.0, 0.0, a_dot]) + U2 * b_dot
    return p, q, v, omega


def noisy_sample(
    t: float, rng: np.random.Generator, orientation_noise_rad: float = ORIENTATION_NOISE_RAD
) -> tuple[float, np.ndarray, np.ndarray]:
    p, q, _, _ = truth(t)
    p = p + POSITION_NOISE_M * rng.standard_normal(3)
    q = quat.multiply(q, quat.exp_map(orientation_noise_rad * rng.standard_normal(3)))
    return T0 + t, p, q


def errors(est: LoadEstimate, t: float) -> tuple[float, float, float, float]:
    """(position m, velocity m/s, ω rad/s, orientation deg) errors against the truth at T0 + t."""
    p, q, v, omega = truth(t)
    return (
        float(np.linalg.norm(est.p - p)),
        float(np.linalg.norm(est.v - v)),
        float(np.linalg.norm(est.omega_body - omega)),
        float(np.degrees(quat.angle_between(est.q, q))),
    )


def run(
    duration_s: float,
    *,
    seed: int = 1,
    dropout: float = 0.05,
    deliver: Callable[[list[tuple[float, float, np.ndarray, np.ndarray]]], list[int]] | None = None,
    estimator: LoadEstimator | None = None,
    orientation_noise_rad: float = ORIENTATION_NOISE_RAD,
) -> tuple[LoadEstimator, np.ndarray]:
    """Feed 120 Hz samples delivered LATENCY_S late and query at 30 Hz ticks.

    Returns the estimator and the (ticks, 4) array of errors at each tick.
    ``deliver`` may permute the delivery order of each tick's batch.
    """
    rng = np.random.default_rng(seed)
    est = estimator or LoadEstimator()
    captures = [k / RATE_HZ for k in range(int(duration_s * RATE_HZ))]
    pending = [
        noisy_sample(t, rng, orientation_noise_rad) for t in captures if rng.random() >= dropout
    ]
    out = []
    i = 0
    for tick in np.arange(0.2, duration_s, 1.0 / 30.0):
        batch = []
        while i < len(pending) and pending[i][0] - T0 + LATENCY_S <= tick:
            t_s, p, q = pending[i]
            batch.append((t_s, t_s + LATENCY_S, p, q))
            i += 1
        order = deliver(batch) if deliver else list(range(len(batch)))
        for j in order:
            t_s, t_rx, p, q = batch[j]
            est.add(t_s, p, q, t_receive_s=t_rx)
        e = est.estimate(T0 + tick)
        assert e is not None
        assert e.age_s == pytest.approx(tick - (est.newest_time_s or 0.0) + T0, abs=1e-6)
        out.append(errors(e, tick))
    return est, np.array(out)


# --- accuracy ------------------------------------------------------------------------


def test_tracks_pose_and_twist_with_latency_noise_and_dropouts() -> None:
    """Worst error over every 30 Hz query of 8 s (120 Hz, 15 ms late, 5 % dropouts)."""
    est, err = run(8.0, orientation_noise_rad=0.001)
    worst = err.max(axis=0)
    assert worst[0] < 0.005, worst
    assert worst[1] < 0.05, worst
    assert worst[2] < 0.1, worst
    assert worst[3] < 0.5, worst
    c = est.counters
    assert c["accepted"] > 0.9 * 8 * RATE_HZ
    assert all(c[k] == 0 for k in COUNTER_KEYS if k != "accepted"), c


def test_accuracy_at_the_sitl_mocap_noise_defaults() -> None:
    """SITL's MoCap defaults (0.5 mm, 2 mrad): RMS within the limits, worst case near them.

    At 2 mrad per axis the ω noise floor of a 0.08 s window is ~0.04 rad/s (1σ
    of the norm), so single queries can exceed 0.1 rad/s; RMS stays at half.
    """
    _, err = run(8.0, orientation_noise_rad=ORIENTATION_NOISE_RAD)
    rms = np.sqrt((err**2).mean(axis=0))
    assert rms[0] < 0.002 and rms[1] < 0.025 and rms[2] < 0.07 and rms[3] < 0.25, rms
    worst = err.max(axis=0)
    assert worst[0] < 0.005 and worst[1] < 0.05 and worst[2] < 0.2 and worst[3] < 0.5, worst


def test_latency_is_compensated() -> None:
    """Without extrapolation the 15 ms delay alone costs ~1 cm; with it, mm."""
    rng = np.random.default_rng(3)
    est = LoadEstimator()
    for k in range(60):
        est.add(*noisy_sample(k / RATE_HZ, rng))
    newest = (est.newest_time_s or 0.0) - T0
    t_query = newest + LATENCY_S
    compensated = est.estimate(T0 + t_query)
    at_sample = est.estimate(T0 + newest)
    assert compensated is not None and at_sample is not None
    assert errors(compensated, t_query)[0] < 0.002
    p_true = truth(t_query)[0]
    assert np.linalg.norm(at_sample.p - p_true) > 2 * np.linalg.norm(compensated.p - p_true)


def test_quadratic_fit_removes_the_lag_of_the_linear_fit_on_clean_data() -> None:
    lin, quad = LoadEstimator(), LoadEstimator(degree=2)
    for k in range(60):
        t = k / RATE_HZ
        p, q, _, _ = truth(t)
        # a hard push: 2 m/s² along x on top of the smooth motion
        p = p + np.array([1.0 * t * t, 0.0, 0.0])
        for est in (lin, quad):
            est.add(T0 + t, p, q)
    t = 59 / RATE_HZ
    v_true = truth(t)[2] + np.array([2.0 * t, 0.0, 0.0])
    e_lin, e_quad = lin.estimate(T0 + t), quad.estimate(T0 + t)
    assert e_lin is not None and e_quad is not None
    assert np.linalg.norm(e_quad.v - v_true) < 1e-3
    assert np.linalg.norm(e_lin.v - v_true) > 0.05  # ≈ 2 m/s² × window / 2


def test_constant_twist_is_recovered_exactly_without_noise() -> None:
    v = np.array([0.3, -0.1, 0.05])
    omega = np.array([0.4, -0.7, 1.2])
    p0, q0 = np.array([1.0, 2.0, 0.5]), quat.from_euler(0.3, 0.2, -1.0)
    est = LoadEstimator()
    for k in range(20):
        p, q = model.discretize_load(p0, q0, v, omega, k / RATE_HZ)
        est.add(T0 + k / RATE_HZ, p, q)
    e = est.estimate(T0 + 19 / RATE_HZ + 0.05)
    assert e is not None
    p, q = model.discretize_load(p0, q0, v, omega, 19 / RATE_HZ + 0.05)
    # capture times at the UNIX epoch are quantised to ~2.4e-7 s: relative 1e-5
    np.testing.assert_allclose(e.v, v, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(e.omega_body, omega, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(e.p, p, atol=1e-6)
    assert quat.angle_between(e.q, q) < 1e-6
    assert e.age_s == pytest.approx(0.05, abs=1e-6)


# --- sample hygiene -------------------------------------------------------------------


def test_out_of_order_and_duplicate_samples_do_not_corrupt_the_estimate() -> None:
    _, reference = run(3.0, seed=5)

    def shuffle_and_repeat(batch: list[tuple[float, float, np.ndarray, np.ndarray]]) -> list[int]:
        order = list(np.random.default_rng(len(batch)).permutation(len(batch)))
        return order + order[: max(1, len(order) // 2)]  # every batch delivered twice in part

    est, err = run(3.0, seed=5, deliver=shuffle_and_repeat)
    np.testing.assert_allclose(err, reference, atol=1e-9)
    c = est.counters
    assert c["duplicate"] > 50 and c["reordered"] > 50, c


def test_late_and_duplicate_samples_are_rejected_and_counted() -> None:
    rng = np.random.default_rng(6)
    est = LoadEstimator()
    samples = [noisy_sample(k / RATE_HZ, rng) for k in range(40)]
    for s in samples:
        est.add(*s)
    t_query = T0 + 40 / RATE_HZ
    before = est.estimate(t_query)
    assert before is not None
    # a duplicate with different contents, and a sample far older than the window
    t_dup, _, q_dup = samples[-1]
    assert not est.add(t_dup, np.array([9.0, 9.0, 9.0]), q_dup)
    assert not est.add(samples[0][0], np.array([9.0, 9.0, 9.0]), samples[0][2])
    after = est.estimate(t_query)
    assert after is not None
    np.testing.assert_array_equal(after.p, before.p)
    np.testing.assert_array_equal(after.q, before.q)
    assert est.counters["duplicate"] == 1 and est.counters["too_old"] == 1


def test_quaternion_sign_flips_do_not_create_a_fake_rotation() -> None:
    rng = np.random.default_rng(8)
    flipped, plain = LoadEstimator(), LoadEstimator()
    for k in range(30):
        t_s, p, q = noisy_sample(k / RATE_HZ, rng)
        plain.add(t_s, p, q)
        flipped.add(t_s, p, -q if k % 3 == 1 else q)
    t = 30 / RATE_HZ
    a, b = plain.estimate(T0 + t), flipped.estimate(T0 + t)
    assert a is not None and b is not None
    np.testing.assert_allclose(b.omega_body, a.omega_body, atol=1e-9)
    assert quat.angle_between(a.q, b.q) < 1e-9
    assert errors(b, t)[2] < 0.1
    assert flipped.counters["sign_flip"] > 5
    # the stored hemisphere is continuous: consecutive estimates stay close as 4-vectors
    flipped.add(T0 + t, *truth(t)[:2])
    c = flipped.estimate(T0 + t + 0.005)
    assert c is not None and float(c.q @ b.q) > 0.99


def test_hemisphere_flip_of_the_first_samples_and_q_equals_minus_q() -> None:
    est = LoadEstimator()
    q = quat.from_euler(0.0, 0.0, 3.0)  # near yaw π: w small, flips are easy
    for k in range(5):
        est.add(T0 + k / RATE_HZ, np.zeros(3), q if k % 2 else -q)
    e = est.estimate(T0 + 4 / RATE_HZ)
    assert e is not None
    np.testing.assert_allclose(e.omega_body, 0.0, atol=1e-9)
    assert quat.angle_between(e.q, q) < 1e-9


@pytest.mark.parametrize(
    ("p", "q", "reason"),
    [
        ([np.nan, 0.0, 1.0], quat.IDENTITY, "non_finite"),
        ([0.0, np.inf, 1.0], quat.IDENTITY, "non_finite"),
        ([0.0, 0.0, 1.0], [np.nan, 0.0, 0.0, 0.0], "non_finite"),
        ([0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0], "bad_quaternion"),
        ([0.0, 0.0, 1.0], [2.0, 0.0, 0.0, 0.0], "bad_quaternion"),
        ([0.0, 0.0], quat.IDENTITY, "malformed"),
        ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0], "malformed"),
        ("abc", quat.IDENTITY, "malformed"),
    ],
)
def test_bad_samples_are_rejected_and_counted(p: object, q: object, reason: str) -> None:
    est = LoadEstimator()
    for k in range(5):
        est.add(T0 + k / RATE_HZ, [0.0, 0.0, 1.0], quat.IDENTITY)
    before = est.estimate(T0 + 5 / RATE_HZ)
    assert not est.add(T0 + 5 / RATE_HZ, p, q)  # type: ignore[arg-type]
    assert est.counters[reason] == 1
    assert est.counters["accepted"] == 5
    after = est.estimate(T0 + 5 / RATE_HZ)
    assert before is not None and after is not None
    np.testing.assert_array_equal(after.p, before.p)


def test_non_finite_time_and_future_samples_are_rejected() -> None:
    est = LoadEstimator()
    assert not est.add(float("nan"), [0.0, 0.0, 1.0], quat.IDENTITY)
    assert not est.add(T0 + 10.0, [0.0, 0.0, 1.0], quat.IDENTITY, t_receive_s=T0)
    assert est.counters["non_finite"] == 1 and est.counters["future"] == 1
    assert est.newest_time_s is None


def test_quaternions_are_normalised() -> None:
    est = LoadEstimator()
    for k in range(4):
        est.add(T0 + k / RATE_HZ, [0.0, 0.0, 1.0], 1.01 * quat.IDENTITY)
    e = est.estimate(T0 + 3 / RATE_HZ)
    assert e is not None
    assert np.linalg.norm(e.q) == pytest.approx(1.0, abs=1e-12)


# --- latency bound, staleness ---------------------------------------------------------


def test_extrapolation_is_bounded() -> None:
    est = LoadEstimator(max_extrapolation_s=0.1)
    assert est.estimate(T0) is None  # nothing yet
    for k in range(2):
        est.add(T0 + k / RATE_HZ, [0.0, 0.0, 1.0], quat.IDENTITY)
    assert est.estimate(T0 + 1 / RATE_HZ) is None  # fewer than min_samples
    est.add(T0 + 2 / RATE_HZ, [0.0, 0.0, 1.0], quat.IDENTITY)
    newest = T0 + 2 / RATE_HZ
    assert est.estimate(newest + 0.099) is not None
    assert est.estimate(newest + 0.101) is None
    assert est.estimate(newest - 0.101) is None


def test_recovers_after_a_dropout_longer_than_the_window() -> None:
    est = LoadEstimator()
    v = np.array([0.5, 0.0, 0.0])
    for k in list(range(10)) + list(range(40, 44)):
        est.add(T0 + k / RATE_HZ, v * k / RATE_HZ, quat.IDENTITY)
    assert est.n_samples == 4  # the window only holds the samples after the gap
    e = est.estimate(T0 + 43 / RATE_HZ)
    assert e is not None
    np.testing.assert_allclose(e.v, v, rtol=1e-5, atol=1e-9)


def test_a_jump_out_of_the_loads_reach_is_rejected_and_a_gap_re_anchors() -> None:
    """A marker swap 8 ms after a pose (0.5 m: the default gate allows 5 m/s · 8 ms +
    5 cm) is rejected, as is a flip by 180°; motion within reach is not. A ghost
    accepted first locks the true poses out for max_extrapolation_s at most."""
    est = LoadEstimator()
    dt = 1 / RATE_HZ
    for k in range(5):
        assert est.add(T0 + k * dt, [0.02 * k, 0.0, 1.0], quat.IDENTITY)
    assert not est.add(T0 + 5 * dt, [0.6, 0.0, 1.0], quat.IDENTITY)
    assert not est.add(T0 + 6 * dt, [0.1, 0.0, 1.0], quat.from_euler(math.pi, 0.0, 0.0))
    assert est.add(T0 + 7 * dt, [0.12, 0.0, 1.0], quat.IDENTITY)
    assert est.counters["jump"] == 2
    ghost = LoadEstimator()
    assert ghost.add(T0, [3.0, 0.0, 1.0], quat.IDENTITY)  # the first pose is a ghost
    assert not ghost.add(T0 + dt, [0.0, 0.0, 1.0], quat.IDENTITY)
    assert ghost.add(T0 + 0.11, [0.0, 0.0, 1.0], quat.IDENTITY)  # past 0.1 s: taken
    ungated = LoadEstimator(gate=None)
    assert ungated.add(T0, [0.0, 0.0, 1.0], quat.IDENTITY)
    assert ungated.add(T0 + dt, [3.0, 0.0, 1.0], quat.IDENTITY)


def test_stale_flips_after_the_timeout() -> None:
    est = LoadEstimator()
    assert est.stale(T0, 0.2)
    est.add(T0, [0.0, 0.0, 1.0], quat.IDENTITY)
    assert not est.stale(T0 + 0.1, 0.2)
    assert not est.stale(T0 + 0.199, 0.2)
    assert est.stale(T0 + 0.201, 0.2)
    # rejected samples do not refresh it
    est.add(T0 + 0.3, [np.nan, 0.0, 1.0], quat.IDENTITY)
    assert est.stale(T0 + 0.3, 0.2)
    est.add(T0 + 0.3, [0.0, 0.0, 1.0], quat.IDENTITY)
    assert not est.stale(T0 + 0.3, 0.2)
    est.reset()
    assert est.stale(T0 + 0.3, 0.2)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"window_s": 0.0},
        {"window_s": float("nan")},
        {"max_extrapolation_s": -1.0},
        {"degree": 3},
        {"min_samples": 1},
        {"max_future_s": float("inf")},
    ],
)
def test_bad_parameters_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        LoadEstimator(**kwargs)  # type: ignore[arg-type]


def test_log_map_inverts_exp_map_and_is_smooth_at_identity() -> None:
    rng = np.random.default_rng(9)
    for _ in range(50):
        phi = rng.normal(size=3)
        phi *= min(1.0, 3.0 / float(np.linalg.norm(phi)))
        np.testing.assert_allclose(log_map(quat.exp_map(phi)), phi, atol=1e-12)
        np.testing.assert_allclose(log_map(-quat.exp_map(phi)), phi, atol=1e-12)
    for scale in (0.0, 1e-9, 1e-7, 1e-5):
        phi = scale * np.array([1.0, -2.0, 0.5])
        np.testing.assert_allclose(log_map(quat.exp_map(phi)), phi, atol=1e-15, rtol=1e-9)


# --- cable state ----------------------------------------------------------------------


@pytest.mark.parametrize("n", [3, 6])
def test_cable_state_is_exact_for_consistent_states(n: int) -> None:
    team = regular_team(n)
    circles = model.team_circles(team)
    rng = np.random.default_rng(10 + n)
    for _ in range(20):
        p_load = rng.normal(size=3)
        q_load = quat.normalize(np.array([1.0, *(0.3 * rng.normal(size=3))]))
        if rng.random() < 0.5:
            q_load = -q_load
        alpha = rng.uniform(np.pi / 4, 2 * np.pi / 3, size=n)
        v_load, omega, omega_alpha = rng.normal(size=3), rng.normal(size=3), rng.normal(size=n)
        p_robots = model.robot_positions(circles, p_load, q_load, alpha)
        v_robots = (
            model.jacobian(circles, q_load, alpha) @ np.concatenate([v_load, omega, omega_alpha])
        ).reshape(n, 3)
        load = LoadEstimate(0.0, p_load, q_load, v_load, omega, 0.0, 10)
        for i, circle in enumerate(circles):
            a, w = cable_state(circle, load, p_robots[i], v_robots[i])
            assert a == pytest.approx(alpha[i], abs=1e-12)
            assert w == pytest.approx(omega_alpha[i], abs=1e-10)
        np.testing.assert_allclose(
            model.cable_angles(circles, p_load, q_load, p_robots), alpha, atol=1e-12
        )


def test_agent_measurement_returns_the_controller_types() -> None:
    from onboard.core.estimator import agent_measurement

    team = regular_team(3)
    circles = model.team_circles(team)
    q_load = quat.from_euler(0.05, -0.1, 0.7)
    p_load = np.array([0.2, 0.1, 1.0])
    alpha = np.array([1.1, 1.2, 1.3])
    p_robots = model.robot_positions(circles, p_load, q_load, alpha)
    load = LoadEstimate(0.0, p_load, q_load, np.zeros(3), np.zeros(3), 0.0, 10)
    lm, rm = agent_measurement(circles[1], load, p_robots[1], [0.1, 0.2, 0.3])
    assert isinstance(lm, LoadMeasurement) and isinstance(rm, RobotMeasurement)
    np.testing.assert_array_equal(lm.p, p_load)
    np.testing.assert_array_equal(lm.q, q_load)
    np.testing.assert_array_equal(rm.p, p_robots[1])
    np.testing.assert_array_equal(rm.v, [0.1, 0.2, 0.3])
    assert rm.alpha == pytest.approx(1.2, abs=1e-12)


def test_estimate_feeds_cable_state_end_to_end() -> None:
    """Robot hanging at a fixed α on the moving load: α and ω_α ≈ 0 from the estimate."""
    team = regular_team(3)
    circle = model.team_circles(team)[0]
    est, _ = run(2.0, seed=11, dropout=0.0)
    t = 2.0 - 1.0 / 30.0
    e = est.estimate(T0 + t)
    assert e is not None
    p, q, v, omega = truth(t)
    alpha = 1.2
    p_robot = model.robot_positions([circle], p, q, [alpha])[0]
    v_robot = (model.jacobian([circle], q, [alpha]) @ np.concatenate([v, omega, [0.0]]))[:3]
    a, w = cable_state(circle, e, p_robot, v_robot)
    assert a == pytest.approx(alpha, abs=np.radians(0.5))
    assert abs(w) < 0.15


def test_the_estimator_stays_in_the_math_core() -> None:
    """docs/design.md §10: onboard.core.estimator imports no asyncio, MAVSDK or Zenoh."""
    import subprocess
    import sys

    code = (
        "import sys, onboard.core.estimator; "
        "print(sorted(m for m in ('asyncio', 'mavsdk', 'zenoh') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
