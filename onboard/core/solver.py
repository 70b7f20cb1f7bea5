"""Gauss-Newton SQP for the OCP: real-time iteration and converged mode.

One SQP step linearises the dynamics and path constraints at the current
guess and solves the resulting QP with a structure-exploiting solver
(HPIPM by default; OSQP / qrqp for comparison). The cost (9)-(10) plus the
ADMM terms of (16) is quadratic in w for given parameters (e_q is linear in
q for a fixed q_d), so its Hessian is exactly the Gauss-Newton Hessian and
constant in w: no indefinite Lagrangian Hessian reaches the QP.

* :meth:`OcpSolver.rti_step` — one warm-started step (real-time iteration);
* :meth:`OcpSolver.solve` — IPOPT on the same NLP to a tolerance (converged).

:func:`ipopt_solver` builds that NLP for IPOPT (also the naive baseline of the
solver benchmark).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from onboard.core.codegen import compiled
from onboard.core.ocp import OcpFunctions

FloatArray = NDArray[np.float64]
QpBackend = Literal["hpipm", "osqp", "qrqp"]

log = logging.getLogger(__name__)

#: HPIPM's interior point (docs/results.md, "The RTI step's QP"). The ``robust``
#: preset, whose residual checks and LQ fallback catch an ill-conditioned QP, but:
#: - it stops at residuals of 1e-5 instead of 1e-8: on the MuJoCo plant's QPs 2
#:   interior-point iterations in half the calls, u0 the same to 7e-6 (an RTI step's
#:   own error is 3e-4 there), no QP failed in ten lockstep flights and both
#:   kicks; ``speed_abs`` at 1e-7 already failed QPs on the yaw rotation, this
#:   preset at 1e-8 none;
#: - no iterative refinement of the corrector step (``itref_corr_max``; 4 in
#:   ``robust``). Dropping the LQ fallback too (``lq_fact`` 0) failed hundreds of
#:   QPs on the yaw rotation and the obstacle, so that stays.
HPIPM_OPTIONS: dict[str, Any] = {
    "mode": "robust",
    "iter_max": 50,
    "res_g_max": 1e-5,
    "res_b_max": 1e-5,
    "res_d_max": 1e-5,
    "res_m_max": 1e-5,
    "itref_corr_max": 0,
}


@dataclass(frozen=True)
class SolverOptions:
    """How the QP of each SQP step is solved."""

    #: QP solver; hpipm exploits the OCP's stage structure (Riccati recursion).
    qp: QpBackend = "hpipm"
    #: Compile the linearisation to C (cached on disk by content hash).
    compile: bool = False
    #: Extra options for the QP plugin, as (name, value) pairs merged over the
    #: defaults (a tuple, so that options can key the solver cache).
    qp_options: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True)
class Bounds:
    """Numeric limits of the OCP's inequalities."""

    alpha_min_rad: float
    alpha_max_rad: float
    a_max_mps2: float
    v_max_mps: float
    #: The arena (docs/design.md §8): the load's and every robot's planned positions
    #: stay in this box at nodes 1..H [m].
    box_min_m: tuple[float, float, float] = (-math.inf, -math.inf, -math.inf)
    box_max_m: tuple[float, float, float] = (math.inf, math.inf, math.inf)


@dataclass(frozen=True)
class StepInfo:
    """Outcome of one SQP step or of a converged solve."""

    ok: bool
    iterations: int
    step_inf_norm: float
    message: str = ""
    #: Interior-point iterations of the step's QP (0: not known, or not a QP step).
    qp_iterations: int = 0


class OcpSolver:
    """Gauss-Newton SQP over an :class:`~onboard.core.ocp.OcpFunctions` (built once)."""

    def __init__(
        self, fns: OcpFunctions, bounds: Bounds, options: SolverOptions | None = None
    ) -> None:
        self.layout = fns.layout
        self._fns = fns
        self._ipopt_cache: dict[tuple[float, int], ca.Function] = {}
        self.options = options or SolverOptions()
        L = self.layout
        hess = ca.hessian(fns.cost, fns.w)[0]
        grad = ca.gradient(fns.cost, fns.w)
        jac = ca.jacobian(fns.constraints, fns.w)
        lin = ca.Function("flycrane_lin", [fns.w, fns.p], [hess, grad, fns.constraints, jac])
        self._lin = compiled(lin) if self.options.compile else lin
        self._h_sparsity = hess.sparsity()
        self._a_sparsity = jac.sparsity()
        n_g = fns.constraints.numel()

        lbg = np.where(fns.eq_mask > 0, 0.0, -np.inf)
        ubg = np.where(fns.eq_mask > 0, 0.0, np.inf)
        ubg[fns.acc_rows] = bounds.a_max_mps2**2
        ubg[fns.vel_rows] = bounds.v_max_mps**2
        lbg[fns.obstacle_rows] = 0.0
        assert lbg.shape == (n_g,)
        self.lbg, self.ubg = lbg, ubg
        self.lbw = np.full(L.n_w, -np.inf)
        self.ubw = np.full(L.n_w, np.inf)
        for h in range(1, L.horizon + 1):
            x = L.x_index(h)
            for k in range(L.n_robots):
                i = self.alpha_index(h, k)
                self.lbw[i], self.ubw[i] = bounds.alpha_min_rad, bounds.alpha_max_rad
            for at in (x, *(x + L.robot_x(k) for k in range(L.n_robots))):  # load, robots
                self.lbw[at : at + 3] = bounds.box_min_m
                self.ubw[at : at + 3] = bounds.box_max_m
        self._x0_idx = L.states[0]
        # node 0 is pinned: rti_step sets it to x0, and its step is zero
        self.lbw[self._x0_idx] = 0.0
        self.ubw[self._x0_idx] = 0.0
        self._qp = self._make_qp()
        self._buffers = _StepBuffers(self._lin, self._qp, L.n_w, n_g)

    def _make_qp(self) -> ca.Function:
        L = self.layout
        opts: dict[str, Any] = {"error_on_fail": False}
        if self.options.qp == "hpipm":
            opts |= {
                "N": L.horizon,
                "nx": [L.nx] * (L.horizon + 1),
                "nu": [L.nu] * L.horizon + [0],
                "ng": L.stage_constraint_counts(),
                # HPIPM boxes every variable; "infinite" bounds become ±inf_bound.
                # With the plugin's default 1e8 the IPM stalls at iter_max on this
                # OCP; 1e4 (far outside any physical value here) converges in ~5.
                "inf": 1e4,
                "hpipm": HPIPM_OPTIONS,
            }
        elif self.options.qp == "osqp":
            opts |= {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6}}
        elif self.options.qp == "qrqp":
            opts |= {"print_iter": False, "print_header": False}
        opts |= dict(self.options.qp_options)
        return ca.conic(
            "flycrane_qp",
            self.options.qp,
            {"h": self._h_sparsity, "a": self._a_sparsity},
            opts,
        )

    def alpha_index(self, h: int, k: int) -> int:
        """Offset in w of robot k's α at node h."""
        L = self.layout
        return L.x_index(h) + L.robot_x(k) + 6

    def rti_step(
        self,
        w: FloatArray,
        p: FloatArray,
        ubw: FloatArray | None = None,
        lbw: FloatArray | None = None,
    ) -> tuple[FloatArray, StepInfo]:
        """One SQP step from ``w`` (node 0 is reset to the parameter x0 first).

        ``ubw`` replaces the upper bounds of w for this step (default: the
        configured ones, :attr:`ubw`; :meth:`onboard.core.mpc.Mpc.set_formation` lowers α's).
        """
        L = self.layout
        b = self._buffers
        b.w[:] = w
        b.w[self._x0_idx] = p[L.params["x0"]]
        b.p[:] = p
        w = b.w
        b.lin()
        np.subtract(self.lbg, b.g, out=b.lba)
        np.subtract(self.ubg, b.g, out=b.uba)
        np.subtract(self.lbw if lbw is None else lbw, w, out=b.lbx)
        np.subtract(self.ubw if ubw is None else ubw, w, out=b.ubx)
        b.lbx[self._x0_idx] = 0.0
        b.ubx[self._x0_idx] = 0.0
        b.qp()
        stats = b.qp.stats()
        dw = b.dw
        ok = bool(stats.get("success", False)) and bool(np.all(np.isfinite(dw)))
        qp_iterations = int(stats.get("iter_count", 0))
        if not ok:
            msg = str(stats.get("return_status", "QP failed"))
            return w.copy(), StepInfo(False, 1, float("nan"), msg, qp_iterations)
        return w + dw, StepInfo(True, 1, float(np.max(np.abs(dw))), "", qp_iterations)

    def solve(
        self,
        w: FloatArray,
        p: FloatArray,
        tol: float = 1e-8,
        max_iter: int = 100,
        ubw: FloatArray | None = None,
        lbw: FloatArray | None = None,
    ) -> tuple[FloatArray, StepInfo]:
        """Solve the NLP to ``tol`` with IPOPT, warm-started at ``w`` (converged mode).

        Full Gauss-Newton steps converge only linearly here: they ignore the
        curvature of the constraints, whose multipliers are large (the robots
        carry the load through (4)). IPOPT uses the exact Hessian and a line
        search, so "converged" means converged.
        """
        L = self.layout
        w = np.array(w, dtype=float)
        x0 = p[L.params["x0"]]
        w[self._x0_idx] = x0
        lbw = (self.lbw if lbw is None else lbw).copy()
        ubw = (self.ubw if ubw is None else ubw).copy()
        lbw[self._x0_idx] = x0
        ubw[self._x0_idx] = x0
        nlp = self._ipopt(tol, max_iter)
        sol = nlp(x0=w, p=p, lbg=self.lbg, ubg=self.ubg, lbx=lbw, ubx=ubw)
        stats = nlp.stats()
        w_new = np.asarray(sol["x"]).ravel()
        ok = bool(stats["success"]) and bool(np.all(np.isfinite(w_new)))
        info = StepInfo(
            ok, int(stats["iter_count"]), float(np.max(np.abs(w_new - w))), stats["return_status"]
        )
        return (w_new if ok else w), info

    def _ipopt(self, tol: float, max_iter: int) -> ca.Function:
        key = (tol, max_iter)
        if key not in self._ipopt_cache:
            self._ipopt_cache[key] = ipopt_solver(self._fns, tol, max_iter)
        return self._ipopt_cache[key]

    def constraint_values(self, w: FloatArray, p: FloatArray) -> FloatArray:
        """The constraint vector g(w) (for checks and diagnostics)."""
        return np.asarray(self._lin(w, p)[2]).ravel()


class _Evaluation:
    """A CasADi function evaluated on fixed numpy arrays, without conversions.

    Handing CasADi a numpy vector costs about 25 µs per conversion here (the QP
    alone takes seven); :meth:`casadi.Function.buffer` evaluates on the arrays'
    memory instead. The pointers are handed over again before every evaluation:
    the HPIPM plugin does not leave its result pointers as it found them (after
    one evaluation it writes its solution nowhere we read).
    """

    def __init__(self, fn: ca.Function, given: dict[str, FloatArray]) -> None:
        assert set(given) <= set(fn.name_in()) | set(fn.name_out()), sorted(given)

        def memory(name: str, size: int) -> FloatArray:
            a = given.get(name)
            if a is None:
                return np.zeros(size)
            assert a.shape == (size,) and a.dtype == np.float64 and a.flags.c_contiguous, name
            return a

        # Every argument and result gets memory, even those left at zero (a guess)
        # or never read (the cost, the multipliers): plugins dereference them.
        self.args = [memory(fn.name_in(i), fn.nnz_in(i)) for i in range(fn.n_in())]
        self.results = [memory(fn.name_out(i), fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buffer, self._eval = fn.buffer()

    def __call__(self) -> None:
        # casadi's stub asks for a size in bytes that its binding takes from the view
        for i, a in enumerate(self.args):
            self._buffer.set_arg(i, a.data)  # type: ignore[call-arg]
        for i, a in enumerate(self.results):
            self._buffer.set_res(i, a.data)  # type: ignore[call-arg]
        self._eval()

    def stats(self) -> dict[str, Any]:
        return dict(self._buffer.stats())


class _StepBuffers:
    """The arrays one RTI step works in: the linearisation's and the QP's data.

    A solver serves one call at a time (every caller is on one thread: the event
    loop, or a lockstep test), so one set of arrays per solver is enough.
    """

    def __init__(self, lin: ca.Function, qp: ca.Function, n_w: int, n_g: int) -> None:
        self.w, self.p = np.zeros(n_w), np.zeros(lin.nnz_in(1))
        self.hess, self.grad = np.zeros(lin.nnz_out(0)), np.zeros(n_w)
        self.g, self.jac = np.zeros(n_g), np.zeros(lin.nnz_out(3))
        self.lba, self.uba = np.zeros(n_g), np.zeros(n_g)
        self.lbx, self.ubx = np.zeros(n_w), np.zeros(n_w)
        self.dw = np.zeros(n_w)
        names = [lin.name_in(0), lin.name_in(1)] + [lin.name_out(i) for i in range(4)]
        arrays = [self.w, self.p, self.hess, self.grad, self.g, self.jac]
        self.lin = _Evaluation(lin, dict(zip(names, arrays, strict=True)))
        self.qp = _Evaluation(
            qp,
            {"h": self.hess, "g": self.grad, "a": self.jac, "lba": self.lba}
            | {"uba": self.uba, "lbx": self.lbx, "ubx": self.ubx, "x": self.dw},
        )


def ipopt_solver(fns: OcpFunctions, tol: float = 1e-8, max_iter: int = 100) -> ca.Function:
    """The same NLP for IPOPT: ``solver(x0=w, p=p, lbg=…, ubg=…, lbx=…, ubx=…)``."""
    opts: dict[str, Any] = {
        "print_time": False,
        "ipopt": {"print_level": 0, "tol": tol, "max_iter": max_iter, "sb": "yes"},
    }
    nlp = {"x": fns.w, "p": fns.p, "f": fns.cost, "g": fns.constraints}
    return ca.nlpsol("flycrane_ipopt", "ipopt", nlp, opts)
