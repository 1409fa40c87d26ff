"""Timing of the RCM trajectory optimiser beside Crocoddyl's FDDP (issue 4, part 7; `rvc bench`).

Both solve the same discrete problem: the optimiser's own CasADi step and
cost functions drive a Crocoddyl action model written in Python (the
DifferentialActionModelFreeFwdDynamics path segfaults with crocoddyl 3.2.1
beside pin 4.1.0, DESIGN.md), from the same smoothstep initial guess.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from rvc.control.rcm_trajectory import NU, NX, RcmTrajectoryOptimizer, rcm_goal_rotation
from rvc.robot.kinematics import SherKinematics

CROCODDYL_MISSING = "not installed (pip install -e '.[bench]')"


def _median(samples) -> float:
    return float(np.median(samples))


def _timed(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` and its wall and CPU times (ms)."""
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args, **kwargs)
    return out, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


class _Eval:
    """A CasADi function evaluated through bound numpy buffers (about 5 us a call, not 200 us)."""

    def __init__(self, fn: ca.Function):
        self.args = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self.outs = [np.zeros(fn.size_out(i)[::-1]) for i in range(fn.n_out())]  # transposed: column-major
        self.buffer, self.eval = fn.buffer()
        for i, a in enumerate(self.args):
            self.buffer.set_arg(i, memoryview(a))
        for i, o in enumerate(self.outs):
            self.buffer.set_res(i, memoryview(o.reshape(-1)))

    def __call__(self, *args) -> list[np.ndarray]:
        for buf, a in zip(self.args, args):
            buf[:] = a
        self.eval()
        return [o.T for o in self.outs]


def _derivatives(opt: RcmTrajectoryOptimizer, par: np.ndarray) -> tuple[_Eval, _Eval, _Eval]:
    """The step and its Jacobians, the stage cost with gradients and Hessians, the terminal cost
    likewise, for the parameters ``par`` (dense outputs)."""
    x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
    f = opt.step(x, u)
    l = opt.stage_cost(x, u, par)
    (lxx, lx), (luu, lu) = ca.hessian(l, x), ca.hessian(l, u)
    lT = opt.terminal_cost(x, par)
    lTxx, lTx = ca.hessian(lT, x)
    dense = lambda name, ins, outs: _Eval(ca.Function(name, ins, [ca.densify(o) for o in outs]))  # noqa: E731
    return (dense("step_d", [x, u], [f, ca.jacobian(f, x), ca.jacobian(f, u)]),
            dense("stage_d", [x, u], [l, lx, lu, lxx, luu, ca.jacobian(lx, u)]),
            dense("terminal_d", [x], [lT, lTx, lTxx]))


def _crocoddyl_problem(x0: np.ndarray, n: int, fns):
    """A Crocoddyl shooting problem of the optimiser's discrete dynamics and cost."""
    import crocoddyl

    step, stage, terminal = fns
    state = crocoddyl.StateVector(NX)

    class Running(crocoddyl.ActionModelAbstract):
        def __init__(self):
            crocoddyl.ActionModelAbstract.__init__(self, state, NU)

        def calc(self, data, x, u=None):
            data.xnext = step(x, u)[0][:, 0]
            data.cost = float(stage(x, u)[0][0, 0])

        def calcDiff(self, data, x, u=None):
            _, data.Fx, data.Fu = step(x, u)
            _, lx, lu, data.Lxx, data.Luu, data.Lxu = stage(x, u)
            data.Lx, data.Lu = lx[:, 0], lu[:, 0]

    class Terminal(crocoddyl.ActionModelAbstract):
        def __init__(self):
            crocoddyl.ActionModelAbstract.__init__(self, state, 0)

        def calc(self, data, x, u=None):
            data.xnext = x
            data.cost = float(terminal(x)[0][0, 0])

        def calcDiff(self, data, x, u=None):
            _, lx, data.Lxx = terminal(x)
            data.Lx = lx[:, 0]

    return crocoddyl.ShootingProblem(x0, [Running()] * n, Terminal())


def _crocoddyl(opt, prob, z_ref: np.ndarray, n_solves: int) -> dict | str:
    """Median FDDP solve time from the optimiser's cold guess, with how far its cost and path end
    up from the optimiser's solution ``z_ref`` (both converged: the same optimum)."""
    try:
        import crocoddyl
    except ImportError:
        return CROCODDYL_MISSING
    fns = _derivatives(opt, prob.par)
    X_ref, _ = opt.split(z_ref)
    cost_ref = opt.objective(z_ref, prob)
    X0, U0 = opt.split(opt.cold_guess(prob))
    runs, solver = [], None
    for _ in range(n_solves):
        solver = crocoddyl.SolverFDDP(_crocoddyl_problem(X0[0], opt.n, fns))
        solver.th_stop = 1e-9  # Crocoddyl's default
        runs.append(_timed(solver.solve, list(X0), list(U0), 200, False))
    X = np.array(solver.xs)
    return {"cold_ms": _median([r[1] for r in runs]), "cold_cpu_ms": _median([r[2] for r in runs]),
            "iterations": int(solver.iter),
            "cost_rel_diff": abs(float(solver.cost) - cost_ref) / cost_ref,
            "max_path_diff_um": float(np.abs(X[:, 0:3] - X_ref[:, 0:3]).max() * 1e3),
            "solver": "FDDP, Python action model on the same CasADi step and cost"}


def bench_optimizer(n_solves: int = 20, duration_s: float = 1.0, move_mm=(1.5, -1.0, -0.5), cycle_s: float = 1 / 30,
                    n_crocoddyl: int = 5, seed: int = 0, opt: RcmTrajectoryOptimizer | None = None) -> dict:
    """Median cold, warm and MPC re-plan solve times (ms) of the fatrop optimiser and Crocoddyl FDDP.

    The task: a ``move_mm`` tip move from a tilted start with the RCM 20 mm up
    the tool axis.  Cold: from the smoothstep guess.  Warm: the same problem
    again from the previous solution.  MPC: ``n_solves`` successive re-plans,
    each from the previous plan's state one camera cycle later plus 1 um of
    measurement noise.  Whole calls are timed, wall and CPU medians (CPU is
    what a quiet machine would show).  ``opt`` reuses a built optimiser.
    """
    kin = SherKinematics()
    q0 = np.array([0.0, 0.0, 0.0, 0.05, -0.1])
    g = kin.tip_pose(q0)
    p0, R0 = g.translation, g.rotation
    p_rcm = p0 - 0.02 * R0[:, 2]
    p_goal = p0 + np.asarray(move_mm, dtype=float) * 1e-3
    R_goal = rcm_goal_rotation(kin, q0, p_goal, p_rcm)
    opt = RcmTrajectoryOptimizer() if opt is None else opt
    args = (p0, R0, np.zeros(6), p_goal, R_goal, p_rcm, duration_s)
    cold = [_timed(opt.solve, *args, warm_start=False) for _ in range(n_solves)]
    z_ref = opt.solution.copy()
    warm = [_timed(opt.solve, *args) for _ in range(n_solves)]
    rng = np.random.default_rng(seed)
    traj, mpc = warm[-1][0], []
    for _ in range(n_solves):
        k = int(np.searchsorted(traj.t, cycle_s))
        mpc.append(_timed(opt.replan, traj.p[k] + rng.normal(0, 1e-6 / np.sqrt(3), 3), traj.R[k], traj.V[k],
                          elapsed_s=traj.t[k]))
        traj = mpc[-1][0]
    ours = {"solver": opt.solver_name, "n_traj": opt.n}
    for name, runs in [("cold", cold), ("warm", warm), ("mpc_replan", mpc)]:
        ours[f"{name}_ms"] = _median([r[1] for r in runs])
        ours[f"{name}_cpu_ms"] = _median([r[2] for r in runs])
        ours[f"{name}_iterations_max"] = max(r[0].iterations for r in runs)
    ours["mpc_replan_p95_ms"] = float(np.percentile([r[1] for r in mpc], 95))
    ours["mpc_rcm_error_max_um"] = max(float(r[0].rcm_errors_m().max()) for r in mpc) * 1e6
    ours["goal_error_um"] = float(np.linalg.norm(cold[-1][0].p[-1] - p_goal) * 1e6)
    ours["rcm_error_max_um"] = float(cold[-1][0].rcm_errors_m().max() * 1e6)
    result = {"task": {"move_mm": list(move_mm), "duration_s": duration_s, "rcm_mm": 20.0}, "ours": ours,
              "frame_ms": cycle_s * 1e3}
    croc = _crocoddyl(opt, opt.problem(*args), z_ref, n_crocoddyl)
    result["crocoddyl"] = croc
    if isinstance(croc, dict):
        result["ratio_crocoddyl_over_ours_cold"] = croc["cold_ms"] / ours["cold_ms"]
        result["ratio_crocoddyl_over_ours_cold_cpu"] = croc["cold_cpu_ms"] / ours["cold_cpu_ms"]
    return result
