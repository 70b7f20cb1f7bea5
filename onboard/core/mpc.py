"""The predictive controller around one OCP: parameters, warm start, plan read-out.

:class:`Mpc` holds the load plus a subset of the robots:

* :func:`local_mpc` — robot i's local problem (16): its load copy and itself,
  load cost weight 1, ADMM terms set per iteration;
* :func:`centralized_mpc` — the centralized problem (8): every robot, load cost
  weight N, no ADMM terms.

The expensive part (symbolic OCP, QP solver, optional C code) is built once per
(problem size, horizon, obstacles, bounds, options) and shared.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from onboard.config import TeamConfig
from onboard.core import formation, model
from onboard.core import quaternion as quat
from onboard.core.codegen import cache_dir
from onboard.core.disturbance import LoadOffset
from onboard.core.ocp import REF_SIZE, Z_FULL, OcpLayout, build_ocp, weight_vector
from onboard.core.reference import ReferenceSample
from onboard.core.solver import Bounds, OcpSolver, SolverOptions, StepInfo

FloatArray = NDArray[np.float64]


_SOLVERS: dict[str, OcpSolver] = {}

#: The separation cap on α (``controller.min_separation_m``) applies from this far
#: into the plan on: a formation that is already too tight gets this long to open
#: up instead of an infeasible first step [s].
SEPARATION_LEAD_S = 0.25
#: Memory of the α offset (:meth:`Mpc.set_state`): how far a robot's real cable angle
#: sits below its plan's, which cables cut short or attachment points off make last [s].
ALPHA_OFFSET_MEMORY_S = 1.0
#: The α offset is never taken larger than this [rad].
ALPHA_OFFSET_MAX_RAD = 0.1


def shared_solver(layout: OcpLayout, bounds: Bounds, options: SolverOptions) -> OcpSolver:
    """One solver per problem structure, shared by every controller that needs it (and,
    compiled, per cache directory: ``flycrane-onboard warmup`` must fill the one it
    is pointed at even in a process that compiled into another)."""
    where = str(cache_dir()) if options.compile else None
    key = repr((layout, bounds, options, where))
    if key not in _SOLVERS:
        _SOLVERS[key] = OcpSolver(build_ocp(layout), bounds, options)
    return _SOLVERS[key]


def team_bounds(team: TeamConfig) -> Bounds:
    """Bounds of (5) and the saturations, α tightened by ``alpha_tightening_rad``; the
    planned load and robots inside the arena."""
    c = team.controller
    m = c.alpha_tightening_rad
    a = team.arena
    return Bounds(
        c.alpha_min_rad + m, c.alpha_max_rad - m, c.a_max_mps2, c.v_max_mps, a.min_m, a.max_m
    )


@dataclass(frozen=True)
class RobotMeasurement:
    """Measured state of one robot: position, velocity, cable angle α_i."""

    p: FloatArray
    v: FloatArray
    alpha: float


@dataclass(frozen=True)
class LoadMeasurement:
    p: FloatArray
    q: FloatArray


class Mpc:
    """Multiple-shooting NMPC for the load and ``robots`` (paper §III-A)."""

    def __init__(
        self,
        team: TeamConfig,
        robots: tuple[int, ...],
        load_factor: float,
        options: SolverOptions | None = None,
    ) -> None:
        c = team.controller
        self.team = team
        self.robots = robots
        self.layout = OcpLayout(len(robots), c.horizon_steps, len(c.obstacles))
        self.solver = shared_solver(self.layout, team_bounds(team), options or SolverOptions())
        circles = model.team_circles(team)
        self.circles = circles
        self._masses = np.array([r.mass_kg for r in team.robots])
        level, zero = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)
        nominal = [ci.point(c.alpha_nominal_rad) for ci in circles]
        hanging = model.load_wrench(team, level, zero, zero, zero)
        self._static_forces = model.cable_forces(team, level, nominal, hanging)
        L = self.layout
        P = L.params
        p = np.zeros(L.n_p)
        p[P["circles"]] = np.concatenate([circles[i].as_vector() for i in robots])
        p[P["alpha_d"]] = c.alpha_nominal_rad
        wt = c.weights
        p[P["weights"]] = weight_vector(
            np.array(wt.p),
            np.array(wt.q),
            np.array(wt.v),
            np.array(wt.omega),
            wt.alpha,
            wt.omega_alpha,
            np.array(wt.u),
            np.array(wt.p_terminal),
            np.array(wt.q_terminal),
            wt.alpha_terminal,
        )
        p[P["load_factor"]] = load_factor
        p[P["dt"]] = c.dt_s
        if c.obstacles:
            p[P["obstacles"]] = np.concatenate(
                [[*o.center_m, o.safe_distance_m] for o in c.obstacles]
            )
        self.p = p
        self.w: FloatArray | None = None
        self.last_info = StepInfo(False, 0, float("nan"), "not solved yet")
        bounds = team_bounds(team)
        sep = c.min_separation_m
        #: Per robot of the problem: the robots that can come within min_separation_m.
        self._close = (
            formation.close_robots(circles, bounds.alpha_min_rad, bounds.alpha_max_rad, sep)
            if sep > 0
            else tuple(() for _ in circles)
        )
        #: Last known α of robots outside this problem (robot index → rad).
        self.formation: dict[int, float] = {}
        #: This tick's (lower, upper) bounds, :meth:`_bounds` (computed once per state).
        self._bounds_cache: tuple[FloatArray | None, FloatArray | None] | None = None
        #: Offsets in w of the problem's k-th robot's α at nodes 0..H, row k.
        self._alpha_at = np.array(
            [
                [self.solver.alpha_index(h, k) for h in range(c.horizon_steps + 1)]
                for k in range(len(robots))
            ]
        )
        #: Per robot of the problem: how far its real cable angle sits below the
        #: plan's, filtered (:meth:`set_state`); the plan's α bounds move by it.
        self.alpha_offset = np.zeros(len(robots))
        #: Its filter's weight on the old value per tick.
        self._alpha_forget = math.exp(-1.0 / (ALPHA_OFFSET_MEMORY_S * c.rate_hz))
        self._lead_node = min(L.horizon, max(1, math.ceil(SEPARATION_LEAD_S / c.dt_s - 1e-9)))
        d = c.disturbance
        #: The load offset the model leaves out (None: not estimated), see :meth:`set_reference`.
        self.offset = (
            LoadOffset(d.memory_s * c.rate_hz, d.max_offset_m, d.gate_m) if d.enabled else None
        )
        #: The offset the last :meth:`set_reference` took off node 0 (zero without estimate).
        self.load_offset_m = np.zeros(3)

    # -- inputs ---------------------------------------------------------------
    def set_state(self, load: LoadMeasurement, robots: Sequence[RobotMeasurement | None]) -> None:
        """Initial state x̂ of (8); cold-starts the guess on first use.

        The load is always the measurement. Each robot is its own shifted plan
        while the measurement is within ``robot_state_tolerance_m`` of it (the
        low-level controller makes the robot follow the plan, and its integrator
        absorbs what the kinematic model leaves out, e.g. the cable tension);
        otherwise the measurement, which restarts the robot's plan from reality.

        While a robot flies on its plan, the plan never sees its real cable angle: a
        cable cut short or an attachment point off keeps the real α off the plan's
        (lockstep MuJoCo, realistic seed 3: robot 2 0.03 rad below on average,
        0.1 at worst on the yaw rotation). :attr:`alpha_offset` filters α_plan −
        α_measured over :data:`ALPHA_OFFSET_MEMORY_S` and moves the robot's α bounds
        by it (:meth:`_bounds`); it restarts at 0 with the plan, skips a
        non-finite α and is capped at :data:`ALPHA_OFFSET_MAX_RAD`, so a wrong pose
        moves the bounds by at most that (the supervisor judges the measured α
        itself, docs/design.md §8).

        A robot given as ``None`` is not measured by whoever runs this problem
        (one agent of the team solving (8) for everyone, see
        :mod:`onboard.control.central`): it is always its shifted plan, and before the
        first plan it is at rest in its nominal configuration under the measured
        load (constraint (4) at α^d of (9)).
        """
        if len(robots) != len(self.robots):
            raise ValueError(f"expected {len(self.robots)} robot states, got {len(robots)}")
        tol = self.team.controller.robot_state_tolerance_m
        parts = [load.p, load.q]
        for k, r in enumerate(robots):
            ix = self.layout.robot_x(k)
            planned = None if self.w is None else self.states()[0, ix : ix + 7].copy()
            if r is None:
                state = self.nominal_robot_state(k, load) if planned is None else planned
            elif planned is not None and tol > 0 and np.linalg.norm(planned[0:3] - r.p) < tol:
                state = planned
                self._learn_alpha_offset(k, float(planned[6]) - float(r.alpha))
            else:
                state = np.concatenate([r.p, r.v, [r.alpha]])
                self.alpha_offset[k] = 0.0
            parts.append(state)
        x0 = np.concatenate(parts).astype(float)
        self.p[self.layout.params["x0"]] = x0
        self._bounds_cache = None
        if self.w is None:
            self.w = self._hover_guess(x0)

    def nominal_robot_state(self, k: int, load: LoadMeasurement) -> FloatArray:
        """[p, v, α] of the problem's k-th robot at rest at α^d under ``load`` (4)."""
        alpha = self.team.controller.alpha_nominal_rad
        circle = model.team_circles(self.team)[self.robots[k]]
        p = model.robot_positions([circle], load.p, load.q, [alpha])[0]
        return np.concatenate([p, np.zeros(3), [alpha]])

    def set_formation(self, alphas: Mapping[int, float]) -> None:
        """The current cable angles of robots outside this problem (e.g. from MoCap).

        They cap this problem's α's (:meth:`alpha_ceilings`) and place those
        robots' cables in the feed-forward's force split (:meth:`cable_feedforward`);
        a robot never reported is taken at α^d, one not in ``alphas`` keeps its
        last angle (the service reports the robots whose status is fresh; a peer
        gone stale is a fault of its own, docs/design.md §8).
        """
        self.formation.update(
            (int(j), float(a)) for j, a in alphas.items() if math.isfinite(float(a))
        )
        self._bounds_cache = None

    def alpha_ceilings(self) -> FloatArray:
        """Per robot of the problem, the largest α that keeps ``controller.min_separation_m``
        from every robot near it (:func:`onboard.core.formation.alpha_ceiling`).

        The other robots are at their current angle: node 0 of this problem for
        its own robots, :attr:`formation` (or α^d) for the rest.
        """
        c = self.team.controller
        x0 = self.p[self.layout.params["x0"]]
        own = {i: float(x0[self.layout.robot_x(k) + 6]) for k, i in enumerate(self.robots)}
        out = np.empty(len(self.robots))
        for k, i in enumerate(self.robots):
            hi = float(self.solver.ubw[self._alpha_at[k, 1]])
            lo = float(self.solver.lbw[self._alpha_at[k, 1]])
            others = [
                (self.circles[j], own.get(j, self.formation.get(j, c.alpha_nominal_rad)))
                for j in self._close[i]
            ]
            out[k] = max(
                lo, formation.alpha_ceiling(self.circles[i], others, c.min_separation_m, lo, hi)
            )
        return out

    def alpha_offset_of(self, robot: int) -> float:
        """:attr:`alpha_offset` of team robot ``robot`` (0 when it is not in this problem)."""
        k = self.robots.index(robot) if robot in self.robots else None
        return 0.0 if k is None else float(self.alpha_offset[k])

    def _learn_alpha_offset(self, k: int, sample: float) -> None:
        """Fold one tick's α_plan − α_measured of the problem's k-th robot into
        :attr:`alpha_offset` (EW over :data:`ALPHA_OFFSET_MEMORY_S`, capped at
        :data:`ALPHA_OFFSET_MAX_RAD`; a non-finite sample is skipped)."""
        if not math.isfinite(sample):
            return
        lam = self._alpha_forget
        new = lam * self.alpha_offset[k] + (1.0 - lam) * sample
        self.alpha_offset[k] = float(np.clip(new, -ALPHA_OFFSET_MAX_RAD, ALPHA_OFFSET_MAX_RAD))

    def _bounds(self) -> tuple[FloatArray | None, FloatArray | None]:
        """The solver's (lower, upper) bounds for this tick (None: the configured ones).

        Upper: the α ceilings from the lead node on. Both: each robot's α bounds of
        (5) moved by its :attr:`alpha_offset` from node 1 on, so that the real cable
        angle, not the plan's, keeps the tightened bounds: a floor raised by a positive
        offset, a ceiling lowered by a negative one, the floor never above the
        ceiling (the separation cap outranks it). The offset moves little per tick
        (its filter), so node 1 can always follow. Computed once per state: the
        ceilings and the offset depend on node 0 only, so every ADMM iteration of a
        tick shares them.
        """
        if self._bounds_cache is not None:
            return self._bounds_cache
        lbw: FloatArray | None = None
        ubw: FloatArray | None = None
        if any(self._close[i] for i in self.robots):
            ubw = self.solver.ubw.copy()
            i = self._alpha_at[:, self._lead_node :]
            ubw[i] = np.minimum(ubw[i], self.alpha_ceilings()[:, None])
        if np.any(self.alpha_offset != 0.0):
            lbw = self.solver.lbw.copy()
            ubw = self.solver.ubw.copy() if ubw is None else ubw
            i = self._alpha_at[:, 1:]
            delta = self.alpha_offset[:, None]
            ubw[i] = np.minimum(ubw[i], self.solver.ubw[i] - np.maximum(0.0, -delta))
            lbw[i] = np.minimum(lbw[i] + np.maximum(0.0, delta), ubw[i])
        self._bounds_cache = (lbw, ubw)
        return self._bounds_cache

    def set_reference(self, ref: ReferenceSample, learn: bool = True) -> None:
        """Reference at nodes 0..H (H+1 samples); quaternions put in the guess's hemisphere.

        With the disturbance estimate on (:attr:`offset`), the load position
        asked for at node h is p_d,h − d(R(q_d,h)); first, unless ``learn`` is False
        (the initial state is not a measurement, or the load is meant to stop
        on the ground), the estimate learns from node 0: the measured load of
        :meth:`set_state` against what the OCP would be asked for with the
        estimate so far (:mod:`onboard.core.disturbance`).
        """
        L = self.layout
        n = L.horizon + 1
        if self.offset is not None:
            p_d = np.reshape(ref.p, (n, 3))
            R_d = quat.rotation_matrices(np.reshape(ref.q, (n, 4)))
            if learn:
                x0 = self.p[L.params["x0"]]
                asked = p_d[0] - self.offset.offset(R_d[0])
                self.offset.update(x0[0:3] - asked, quat.to_rotation_matrix(x0[3:7]))
            offsets = self.offset.offset(R_d)
            self.load_offset_m = offsets[0].copy()
            ref = dataclasses.replace(ref, p=p_d - offsets)
        q = np.array(ref.q, dtype=float).reshape(n, 4)
        if self.w is not None:
            q_guess = self.w[L.states[:, 3:7]]
            q = np.where(np.sum(q * q_guess, axis=1, keepdims=True) < 0, -q, q)
        block = np.hstack(
            [
                np.reshape(ref.p, (n, 3)),
                q,
                np.reshape(ref.v, (n, 3)),
                np.reshape(ref.omega, (n, 3)),
                np.reshape(ref.a, (n, 3)),
            ]
        )
        assert block.shape == (n, REF_SIZE)
        self.p[L.params["ref"]] = block.ravel()  # node-major, as the OCP reads it

    def set_admm(self, W: FloatArray, G: FloatArray) -> None:
        """ADMM penalty of (16) in the OCP's 9-entry layout (see :mod:`onboard.core.admm`)."""
        P = self.layout.params
        self.p[P["admm_w"]] = W
        self.p[P["admm_g"]] = np.asarray(G).reshape(-1)

    # -- solving --------------------------------------------------------------
    def step(self) -> StepInfo:
        """One primal solve in the configured mode (RTI or converged)."""
        c = self.team.controller
        if c.solve_mode == "rti":
            return self.rti()
        return self.converge(c.converged_tol, c.converged_max_iter)

    def rti(self) -> StepInfo:
        assert self.w is not None, "set_state first"
        lbw, ubw = self._bounds()
        w, info = self.solver.rti_step(self.w, self.p, ubw, lbw)
        return self._accept(w, info)

    def converge(self, tol: float = 1e-8, max_iter: int = 100) -> StepInfo:
        assert self.w is not None, "set_state first"
        lbw, ubw = self._bounds()
        w, info = self.solver.solve(self.w, self.p, tol, max_iter, ubw, lbw)
        return self._accept(w, info)

    def _accept(self, w: FloatArray, info: StepInfo) -> StepInfo:
        """Keep a solution only if the solver succeeded and it is finite (docs/design.md §8)."""
        if info.ok and not np.all(np.isfinite(w)):
            info = StepInfo(False, info.iterations, info.step_inf_norm, "non-finite solution")
        if info.ok:
            self.w = w
        self.last_info = info
        return info

    def shift(self, dt_s: float) -> None:
        """Warm start for the next tick: the plan as it stands ``dt_s`` later.

        Node h of the result is the plan's state at h·Δt + dt_s, propagated
        exactly from the node before it with the input active there (the exact
        discretisation of (1)-(3)), and its input is the one active at that
        time; past the horizon the last input continues. So a robot that did
        what the plan said is exactly at node 0 of the shifted plan.
        """
        if self.w is None:
            return
        L = self.layout
        dt = self.team.controller.dt_s
        t = np.arange(L.horizon + 1) * dt + dt_s
        j = np.minimum(np.floor(t / dt + 1e-9).astype(np.int64), L.horizon - 1)
        tau = (t - j * dt)[:, None]
        x, u = self.states()[j], self.inputs()[j]
        new = x.copy()
        new[:, 0:3] = x[:, 0:3] + tau * u[:, 0:3]
        new[:, 3:7] = quat_step(x[:, 3:7], u[:, 3:6] * tau)
        for k in range(L.n_robots):
            ix, iu = L.robot_x(k), L.robot_u(k)
            a = u[:, iu : iu + 3]
            new[:, ix : ix + 3] = x[:, ix : ix + 3] + tau * x[:, ix + 3 : ix + 6] + 0.5 * tau**2 * a
            new[:, ix + 3 : ix + 6] = x[:, ix + 3 : ix + 6] + tau * a
            new[:, ix + 6] = x[:, ix + 6] + tau[:, 0] * u[:, iu + 3]
        w = self.w.copy()
        w[L.states] = new
        w[L.inputs] = u[: L.horizon]
        self.w = w

    # -- outputs --------------------------------------------------------------
    def consensus_full(self) -> FloatArray:
        """(H, 9) [p_L,h+1, v_L,h, ω_L,h] of the current plan."""
        assert self.w is not None
        return self.w[self.layout.consensus]

    def states(self) -> FloatArray:
        assert self.w is not None
        return self.w[self.layout.states]

    def inputs(self) -> FloatArray:
        assert self.w is not None
        return self.w[self.layout.inputs]

    def predicted_load(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(p_L, q_L, v_L, ^L ω_L) of the load at node 0 of the current plan.

        After :meth:`shift` this is the model's prediction (1)-(2) of the load
        at the new tick from the last plan: what the controller flies on while
        the load is unobserved for a moment (a MoCap gap shorter than
        ``mocap_timeout_s``, docs/design.md §8).
        """
        x, u = self.states()[0], self.inputs()[0]
        return x[0:3].copy(), quat.normalize(x[3:7]), u[0:3].copy(), u[3:6].copy()

    def robot_setpoint(self, k: int, t_ahead_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p, v, a) of the problem's k-th robot ``t_ahead_s`` into the plan.

        Exact for the piecewise-constant accelerations of (1).
        """
        L = self.layout
        dt = self.team.controller.dt_s
        h = int(np.clip(np.floor(t_ahead_s / dt), 0, L.horizon - 1))
        s = t_ahead_s - h * dt
        ix, iu = L.robot_x(k), L.robot_u(k)
        x, u = self.states()[h], self.inputs()[h]
        p, v, a = x[ix : ix + 3], x[ix + 3 : ix + 6], u[iu : iu + 3]
        a_sp = a.copy()
        if self.team.controller.cable_feedforward:
            a_sp = a_sp + self.cable_feedforward(h, s)[self.robots[k]]
        return p + v * s + 0.5 * a * s * s, v + a * s, a_sp

    def cable_feedforward(self, h: int, s: float) -> FloatArray:
        """(F_i − F_i°) / m_i of every robot at time h·Δt + s of the plan, (N, 3) [m/s²].

        F_i are the cable forces (:func:`onboard.core.model.cable_forces`) the
        load's wrench needs with the reference's acceleration and angular
        velocity/acceleration at that time, in the plan's load attitude and cable
        angles; F_i° the same for the load hanging still, level, at α^d. A
        low-level integrator holds a constant share (F_i° or near it) and cannot
        follow the rest: on a circle it rotates, in a rotation the static share
        moves between the robots. Each robot's term is capped at m_L g / m_i.

        Robots outside this problem (a local problem (16)) are at their current
        angle, :attr:`formation`, as the separation cap takes them; α^d when never
        reported. At α^d for all of them, the split of a local problem differed
        from the centralized plan's wherever the formation leaves α^d: on the yaw
        rotation (roll and pitch of 10°) the load strayed 16 mm RMS against
        2.5 mm centralized (lockstep MuJoCo; 3.1 mm with the current angles).
        """
        L = self.layout
        c = self.team.controller
        ref = self.p[L.params["ref"]].reshape(L.horizon + 1, REF_SIZE)
        f = s / c.dt_s
        a_load = (1.0 - f) * ref[h, 13:16] + f * ref[h + 1, 13:16]
        omega = (1.0 - f) * ref[h, 10:13] + f * ref[h + 1, 10:13]
        omega_dot = (ref[h + 1, 10:13] - ref[h, 10:13]) / c.dt_s
        x = self.states()[h]
        alpha = np.array(
            [self.formation.get(i, c.alpha_nominal_rad) for i in range(self.team.n_robots)]
        )
        for j, i in enumerate(self.robots):
            alpha[i] = x[L.robot_x(j) + 6]
        rel = np.array([ci.point(float(a)) for ci, a in zip(self.circles, alpha, strict=True)])
        wrench = model.load_wrench(self.team, x[3:7], a_load, omega, omega_dot)
        forces = model.cable_forces(self.team, x[3:7], rel, wrench)
        ff = (forces - self._static_forces) / self._masses[:, None]
        # Near a singular cable layout the statics ask for huge opposing tensions:
        # never ask one robot for more than the whole load's weight.
        norm = np.linalg.norm(ff, axis=1, keepdims=True)
        limit = self.team.load.mass_kg * model.GRAVITY_MPS2 / self._masses[:, None]
        return np.where(norm > limit, ff * limit / np.maximum(norm, 1e-12), ff)

    def _hover_guess(self, x0: FloatArray) -> FloatArray:
        L = self.layout
        w = np.zeros(L.n_w)
        w[L.states] = x0
        return w


def quat_step(q: FloatArray, phi: FloatArray) -> FloatArray:
    """Row-wise q ⊗ exp(φ/2) for rotation vectors φ (the exact step of (2)), unit rows."""
    out = quat.multiply(q, quat.exp_map(phi))
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def local_mpc(team: TeamConfig, index: int, options: SolverOptions | None = None) -> Mpc:
    """Robot ``index``'s local problem (16)."""
    return Mpc(team, (index,), 1.0, options)


def centralized_mpc(team: TeamConfig, options: SolverOptions | None = None) -> Mpc:
    """The centralized problem (8): cost N ℓ_L + Σ ℓ_i."""
    return Mpc(team, tuple(range(team.n_robots)), float(team.n_robots), options)


__all__ = ["Z_FULL", "Mpc", "centralized_mpc", "local_mpc"]
