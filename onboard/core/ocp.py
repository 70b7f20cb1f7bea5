"""The multiple-shooting OCP of the paper, local (16) and centralized (8).

One builder serves both: a problem carries the load plus ``n_robots`` robots.

* centralized (8): all N robots, load cost weighted by N, no ADMM terms;
* local (16) of robot i: the load copy plus robot i only, load cost weight 1,
  and the ADMM terms q_iᵀ z_i + ρ Σ_j ||z_i − ½(z_i^k + z_j^k)||², which are
  expanded to Σ_h [zᵀ diag(W) z + G_hᵀ z] with W = |N_i| ρ and
  G_h = q_i,h − ρ Σ_j (z_i,h^k + z_j,h^k) (see :mod:`onboard.core.admm`).

Decision vector, stage-ordered for HPIPM: w = [x_0, u_0, x_1, u_1, …, x_H] with
x = [p_L, q_L, {p_i, v_i, α_i}] and u = [v_L, ^L ω_L, {a_i, ω_αi}].
Node 0 is pinned to the measured state; the geometric constraint (4), the α
bounds (5), ||v_i|| ≤ v_max and the obstacle distances apply at nodes 1..H,
||a_i|| ≤ a_max at inputs 0..H-1.

The consensus vector of node h (docs/design.md §5) is z_h = [p_L,h+1, v_L,h, ω_L,h]
restricted to the configured parts: the input of step h and the position it
leads to. The OCP always carries all nine entries; unused parts get zero
weight, so one compiled problem serves every consensus choice.

Everything that changes between calls is a parameter (initial state, circle
geometry, reference, weights, Δt, ADMM data, obstacle centres), so the
expensive construction depends only on (n_robots, H, number of obstacles).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from onboard.core import symbolic as sym

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: Numbers per reference node: p_d, q_d, v_d, ω_d (load) and a_d (robots).
REF_SIZE = 16
#: Numbers in the weight parameter block (see :func:`weight_vector`).
WEIGHT_SIZE = 24
#: Numbers per circle: centre, e, f, radius.
CIRCLE_SIZE = 10
#: All consensus entries per node: position (3), velocity (3), angular velocity (3).
Z_FULL = 9


@dataclass(frozen=True)
class OcpLayout:
    """Index bookkeeping of one OCP: sizes, decision vector and parameters."""

    n_robots: int
    horizon: int
    n_obstacles: int = 0

    @property
    def nx(self) -> int:
        return 7 + 7 * self.n_robots

    @property
    def nu(self) -> int:
        return 6 + 4 * self.n_robots

    @property
    def n_w(self) -> int:
        return self.horizon * (self.nx + self.nu) + self.nx

    def x_index(self, h: int) -> int:
        """Offset of x_h in w."""
        return h * (self.nx + self.nu)

    def u_index(self, h: int) -> int:
        """Offset of u_h in w."""
        return h * (self.nx + self.nu) + self.nx

    def robot_x(self, k: int) -> int:
        """Offset of robot k's [p, v, α] inside x."""
        return 7 + 7 * k

    def robot_u(self, k: int) -> int:
        """Offset of robot k's [a, ω_α] inside u."""
        return 6 + 4 * k

    @cached_property
    def states(self) -> IntArray:
        """Indices of x_0..x_H in w, shape (H+1, nx)."""
        return np.array(
            [np.arange(self.x_index(h), self.x_index(h) + self.nx) for h in range(self.horizon + 1)]
        )

    @cached_property
    def inputs(self) -> IntArray:
        """Indices of u_0..u_{H-1} in w, shape (H, nu)."""
        return np.array(
            [np.arange(self.u_index(h), self.u_index(h) + self.nu) for h in range(self.horizon)]
        )

    @cached_property
    def consensus(self) -> IntArray:
        """Indices in w of the full consensus vector, shape (H, 9): [p_L,h+1, v_L,h, ω_L,h]."""
        return np.hstack([self.states[1:, 0:3], self.inputs[:, 0:6]])

    @cached_property
    def params(self) -> dict[str, slice]:
        """Parameter blocks and their slices in the parameter vector."""
        sizes = {
            "x0": self.nx,
            "circles": CIRCLE_SIZE * self.n_robots,
            "ref": REF_SIZE * (self.horizon + 1),
            "alpha_d": self.n_robots,
            "weights": WEIGHT_SIZE,
            "load_factor": 1,
            "dt": 1,
            "admm_w": Z_FULL,
            "admm_g": Z_FULL * self.horizon,
            "obstacles": 4 * self.n_obstacles,
        }
        out: dict[str, slice] = {}
        start = 0
        for name, size in sizes.items():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def n_p(self) -> int:
        return max(s.stop for s in self.params.values())

    def stage_constraint_counts(self) -> list[int]:
        """Non-dynamic constraint rows per stage 0..H (HPIPM's ``ng``)."""
        per_robot_mid = 3 + 1 + 1 + self.n_obstacles  # (4), ||a||, ||v||, obstacles
        per_robot_end = 3 + 1 + self.n_obstacles  # (4), ||v||, obstacles
        return (
            [self.n_robots]
            + [self.n_robots * per_robot_mid] * (self.horizon - 1)
            + [self.n_robots * per_robot_end]
        )


def weight_vector(
    p: np.ndarray,
    q: np.ndarray,
    v: np.ndarray,
    omega: np.ndarray,
    alpha: float,
    omega_alpha: float,
    u: np.ndarray,
    p_terminal: np.ndarray,
    q_terminal: np.ndarray,
    alpha_terminal: float,
) -> FloatArray:
    """Pack the diagonal weights of (9)-(10) into the OCP's weight block."""
    return np.concatenate(
        [p, q, v, omega, [alpha, omega_alpha], u, p_terminal, q_terminal, [alpha_terminal]]
    ).astype(float)


@dataclass(frozen=True)
class OcpFunctions:
    """The symbolic OCP as CasADi objects (built once)."""

    layout: OcpLayout
    w: ca.SX
    p: ca.SX
    cost: ca.SX
    constraints: ca.SX
    #: 1 for the equality rows of ``constraints`` (dynamics gaps and (4)).
    eq_mask: FloatArray
    #: Rows of ||a_i||², ||v_i||² and ||p_i − c_o||² − d_safe²; their bounds
    #: come from the configuration (:class:`~onboard.core.solver.OcpSolver`).
    acc_rows: IntArray
    vel_rows: IntArray
    obstacle_rows: IntArray


def build_ocp(layout: OcpLayout) -> OcpFunctions:
    """Transcribe (8)/(16) with multiple shooting (paper §III-A, eqs. (9)-(10), (14), (16))."""
    L = layout
    H = L.horizon
    w = ca.SX.sym("w", L.n_w)
    p = ca.SX.sym("p", L.n_p)
    P = L.params

    def x(h: int) -> ca.SX:
        return w[L.x_index(h) : L.x_index(h) + L.nx]

    def u(h: int) -> ca.SX:
        return w[L.u_index(h) : L.u_index(h) + L.nu]

    circles = [p[P["circles"]][CIRCLE_SIZE * k : CIRCLE_SIZE * (k + 1)] for k in range(L.n_robots)]
    ref = ca.reshape(p[P["ref"]], REF_SIZE, H + 1)
    alpha_d = p[P["alpha_d"]]
    wt = p[P["weights"]]
    Wp, Wq, Wv, Ww = wt[0:3], wt[3:6], wt[6:9], wt[9:12]
    Wa, Wwa, Wu = wt[12], wt[13], wt[14:17]
    WpT, WqT, WaT = wt[17:20], wt[20:23], wt[23]
    load_factor = p[P["load_factor"]]
    dt = p[P["dt"]]
    admm_w = p[P["admm_w"]]
    admm_g = ca.reshape(p[P["admm_g"]], Z_FULL, H)
    obstacles = ca.reshape(p[P["obstacles"]], 4, L.n_obstacles) if L.n_obstacles else None

    def wsq(weight: ca.SX, err: ca.SX) -> ca.SX:
        return ca.sum1(weight * err * err)

    cost = ca.SX(0)
    rows: list[ca.SX] = []
    kinds: list[str] = []

    def add(expr: ca.SX, kind: str) -> None:
        rows.append(expr)
        kinds.extend([kind] * expr.numel())

    for h in range(H + 1):
        xh = x(h)
        pL, qL = xh[0:3], xh[3:7]
        r = ref[:, h]
        e_q = sym.quat_error(r[3:7], qL)
        terminal = h == H
        cost += load_factor * (
            wsq(WpT if terminal else Wp, r[0:3] - pL) + wsq(WqT if terminal else Wq, e_q)
        )
        if not terminal:
            uh = u(h)
            cost += load_factor * (wsq(Wv, r[7:10] - uh[0:3]) + wsq(Ww, r[10:13] - uh[3:6]))
            z = ca.vertcat(x(h + 1)[0:3], uh[0:6])
            cost += ca.sum1(admm_w * z * z) + ca.dot(admm_g[:, h], z)
            # dynamics gap of stage h comes first (HPIPM stage ordering)
            x_next = x(h + 1)
            pL_n, qL_n = sym.load_step(pL, qL, uh[0:3], uh[3:6], dt)
            gap = [pL_n - x_next[0:3], qL_n - x_next[3:7]]
            for k in range(L.n_robots):
                ix, iu = L.robot_x(k), L.robot_u(k)
                pi_n, vi_n = sym.robot_step(
                    xh[ix : ix + 3], xh[ix + 3 : ix + 6], uh[iu : iu + 3], dt
                )
                alpha_n = xh[ix + 6] + dt * uh[iu + 3]
                gap += [
                    pi_n - x_next[ix : ix + 3],
                    vi_n - x_next[ix + 3 : ix + 6],
                    alpha_n - x_next[ix + 6],
                ]
            add(ca.vertcat(*gap), "gap")
        # robot costs and path constraints of stage h
        R = sym.rotation_matrix(qL)
        for k in range(L.n_robots):
            ix, iu = L.robot_x(k), L.robot_u(k)
            pi, vi, ai = xh[ix : ix + 3], xh[ix + 3 : ix + 6], xh[ix + 6]
            cost += (WaT if terminal else Wa) * (alpha_d[k] - ai) ** 2
            if not terminal:
                uk = u(h)[iu : iu + 4]
                cost += Wwa * uk[3] ** 2 + wsq(Wu, r[13:16] - uk[0:3])
            if h > 0:
                add(pi - pL - ca.mtimes(R, sym.circle_point(circles[k], ai)), "eq")
            if not terminal:
                add(ca.dot(uk[0:3], uk[0:3]), "acc")
            if h > 0:
                add(ca.dot(vi, vi), "vel")
                for o in range(L.n_obstacles):
                    assert obstacles is not None
                    d = pi - obstacles[0:3, o]
                    add(ca.dot(d, d) - obstacles[3, o] ** 2, "obs")

    kinds_arr = np.array(kinds)
    return OcpFunctions(
        layout=L,
        w=w,
        p=p,
        cost=cost,
        constraints=ca.vertcat(*rows),
        eq_mask=np.isin(kinds_arr, ["gap", "eq"]).astype(float),
        acc_rows=np.flatnonzero(kinds_arr == "acc"),
        vel_rows=np.flatnonzero(kinds_arr == "vel"),
        obstacle_rows=np.flatnonzero(kinds_arr == "obs"),
    )
