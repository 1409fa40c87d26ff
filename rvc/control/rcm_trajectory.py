"""RCM-constrained trajectory optimisation on SE(3) (paper, Optimal Control Formulation).

The tool tip is a fully actuated rigid body: g_dot = g V^, V_dot = F(g, V, u)
with Euler's equations for the rotation, and the cost (paper eq. opt_ctrl) is

    1/2 [ ||p_f - p_N||^2_P_p + ||log(R_f^T R_N)||^2_P_R ]
    + sum_k h [ 1/2 ||u_k||^2_R + w_s ||(I - r_z r_z^T)(p_rcm - p_k)||^2 ],

plus a terminal velocity penalty so every plan ends at rest.  It is discretised
with N_traj steps, controls constant over each (R_{k+1} = R_k exp(w_k h),
p_{k+1} = p_k + R_k v_k h, V_{k+1} = V_k + h F(V_k, u_k)), written directly in
CasADi (Pinocchio's CasADi bindings are not in the pin wheel) and solved with
fatrop (variables interleaved x0, u0, x1, ...; SX, expanded), ipopt as the fallback.

The problem is posed internally in the frame of the start pose g0 (so the
rotation state starts at I and stays near it), in millimetres, and in time
normalised by the duration (tau = t / T, h = 1 / N).  The rigid-body dynamics
are invariant under that time scaling (u scales with T^-2), so the planned
path does not depend on ``duration_s`` and the problem is equally well scaled
for every move.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import pinocchio as pin

from rvc.robot.kinematics import as_joint_vector

MM = 1e3  # internal length unit: millimetres per metre
NX, NU = 18, 6  # state [p (3), R (9, column-major), v (3), w (3)], input [force (3), torque (3)]
NPAR = 21  # parameters: V0 (6), goal position (3), goal rotation (9), RCM point (3), in the start frame
MAX_REORIENT_RAD = np.pi / 2
MAX_GN_STEP_RAD = 0.1  # largest roll/tilt step of rcm_goal_rotation's Gauss-Newton


def _vector(value, name: str, n: int = 3) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite vector of shape ({n},), got {value!r}")
    return arr


def _rotation(value, name: str) -> np.ndarray:
    arr = np.array(value, dtype=float)
    if arr.shape != (3, 3) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite 3x3 rotation matrix, got shape {arr.shape}")
    if np.abs(arr.T @ arr - np.eye(3)).max() > 1e-6 or np.linalg.det(arr) < 0:
        raise ValueError(f"{name} is not a rotation matrix (R^T R != I or det(R) < 0)")
    return arr


def rcm_error_m(p, R, p_rcm) -> float:
    """Sclera constraint residual ||(I - r_z r_z^T)(p_rcm - p)|| with r_z = R e_z (paper eq. problem_sclera)."""
    return rcm_distance_m(_vector(p, "p"), _rotation(R, "R")[:, 2], _vector(p_rcm, "p_rcm"))


def rcm_distance_m(p: np.ndarray, r_z: np.ndarray, p_rcm: np.ndarray) -> float:
    """:func:`rcm_error_m` of float arrays already known good (a kinematic pose's position and tool axis z):
    the control ticks' path, without the checks (3 us against 18)."""
    d = p_rcm - p
    return float(np.linalg.norm(d - r_z * (r_z @ d)))


def _point_tool_axis(kin, q: np.ndarray, target: np.ndarray, max_iter: int) -> np.ndarray:
    """Step-limited Gauss-Newton on (roll, tilt) of ``q`` until the tip z axis is ``target``."""
    q = q.copy()
    for _ in range(max_iter):
        r_z = kin.tip_pose(q).rotation[:, 2]
        err = target - r_z
        if np.linalg.norm(err) < 1e-12:
            break
        # d r_z / dt = w x r_z = -[r_z]x w, with w the world-aligned angular velocity of roll, tilt.
        A = -pin.skew(r_z) @ kin.spatial_jacobian(q)[3:, 3:]
        dq = np.linalg.lstsq(A, err, rcond=None)[0]
        q[3:] += dq * min(1.0, MAX_GN_STEP_RAD / np.linalg.norm(dq))
    return q


def rcm_goal_rotation(kin, q, p_goal, p_rcm, max_iter: int = 50) -> np.ndarray:
    """R_desired: the reachable tip rotation whose z axis points from ``p_rcm`` through ``p_goal``.

    The SHER sets the tool axis with roll and tilt only (the spin about the
    axis follows from the kinematics), so Gauss-Newton on (roll, tilt),
    starting from ``q`` (then from mid-range roll with mid, low and high tilt
    if that lands outside the limits across the singular horizontal tip),
    drives the tip z axis onto the wanted direction; the tip rotation at the
    solution is returned (paper: "simple trigonometric relationships").
    ValueError when no such roll, tilt is within the joint limits.
    """
    q = as_joint_vector(q)
    axis = _vector(p_goal, "p_goal") - _vector(p_rcm, "p_rcm")
    if np.linalg.norm(axis) < 1e-6:
        raise ValueError("p_goal and p_rcm coincide: the tool axis through them is undefined")
    target = axis / np.linalg.norm(axis)
    (roll_lo, tilt_lo), (roll_hi, tilt_hi) = kin.lower[3:], kin.upper[3:]
    roll_mid, tilt_mid = (roll_lo + roll_hi) / 2, (tilt_lo + tilt_hi) / 2
    found = []
    for start in (q[3:], (roll_mid, tilt_mid), (roll_mid, tilt_lo), (roll_mid, tilt_hi)):
        sol = _point_tool_axis(kin, np.concatenate((q[:3], start)), target, max_iter)
        R = kin.tip_pose(sol).rotation
        if np.linalg.norm(R[:, 2] - target) < 1e-9:
            if np.all(sol[3:] >= kin.lower[3:]) and np.all(sol[3:] <= kin.upper[3:]):
                return R.copy()
            found.append(np.rad2deg(sol[3:]).round(2).tolist())
    raise ValueError(
        f"no roll, tilt within +-{np.rad2deg(kin.upper[3:]).round(1).tolist()} deg points the tool axis along "
        f"{target.round(4).tolist()} (Gauss-Newton found {found or 'nothing'})"
    )


@dataclass(frozen=True)
class Trajectory:
    """A planned motion, SI units: ``t`` (N+1,) s from the start, ``p`` (N+1, 3) m, ``R`` (N+1, 3, 3),
    ``V`` (N+1, 6) body twists [v (m/s), w (rad/s)], ``u`` (N, 6) force/torque inputs, and solve facts."""

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    V: np.ndarray
    u: np.ndarray
    p_rcm: np.ndarray
    solve_ms: float
    iterations: int
    success: bool
    status: str

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])

    def twist_at(self, t: float) -> np.ndarray:
        """The planned body twist (6,) ``t`` s after the start (held past either end)."""
        return np.array([np.interp(t, self.t, self.V[:, i]) for i in range(6)])

    def rcm_errors_m(self) -> np.ndarray:
        """Sclera residual (m) at every state."""
        d = self.p_rcm - self.p
        r_z = self.R[:, :, 2]
        return np.linalg.norm(d - r_z * np.sum(r_z * d, axis=1, keepdims=True), axis=1)


def _hat(w):
    return ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]), ca.horzcat(-w[1], w[0], 0))


def _vee(S):
    return ca.vertcat(S[2, 1], S[0, 2], S[1, 0])


def rigid_body_step(x, u, h, mass, inertia):
    """One step of the paper's rigid body, controls constant over the step (Lie-group Euler):
    R_{k+1} = R_k exp(w_k h), p_{k+1} = p_k + R_k v_k h, V_{k+1} = V_k + h F(V_k, u_k).

    The SO(3) exponential (Rodrigues) uses Taylor series of its coefficients
    in theta^2, with no branch at theta = 0; the truncation error is below
    1e-12 for the per-step angles of a plan (|w h| < 0.05 rad: a quarter turn
    over 64 steps), so R stays a rotation.
    """
    p, R, v, w = x[0:3], ca.reshape(x[3:12], 3, 3), x[12:15], x[15:18]
    phi = w * h
    t2 = ca.dot(phi, phi)
    P = _hat(phi)
    R_next = R @ (ca.DM.eye(3) + (1 - t2 / 6 * (1 - t2 / 20)) * P + 0.5 * (1 - t2 / 12 * (1 - t2 / 30)) * (P @ P))
    J = ca.DM(inertia)
    v_next = v + h * u[0:3] / mass
    w_next = w + h * (ca.cross(J * w, w) + u[3:6]) / J  # Euler's equations
    return ca.vertcat(p + R @ v * h, ca.reshape(R_next, 9, 1), v_next, w_next)


def rcm_residual(x, p_rcm):
    """(I - r_z r_z^T)(p_rcm - p) for the state ``x`` (CasADi)."""
    d = p_rcm - x[0:3]
    r_z = x[9:12]
    return d - r_z * ca.dot(r_z, d)


def so3_log(E):
    """log(E)^vee, smooth at the identity: theta / (2 sin theta) (E - E^T)^vee."""
    c = (ca.trace(E) - 1) / 2
    x = 1 - c
    ratio = ca.if_else(x > 1e-6, ca.acos(c) / ca.sqrt(1 - c * c), 1 + x / 3)
    return 0.5 * ratio * _vee(E - E.T)


@dataclass(frozen=True)
class Problem:
    """One planning problem: world start pose, duration (s), the solver's parameter vector
    (internal V0, goal position, goal rotation, RCM point, all in the start frame), and the SI goal."""

    g0: pin.SE3
    duration_s: float
    par: np.ndarray
    p_goal: np.ndarray
    R_goal: np.ndarray
    p_rcm: np.ndarray


class RcmTrajectoryOptimizer:
    """Plans RCM-constrained tip trajectories (paper eq. opt_ctrl) with N_traj = ``n_traj`` steps.

    Weights are in the internal units (mm, rad, time normalised by the
    duration): ``w_position`` on the terminal position (mm^-2),
    ``w_orientation`` on the terminal log(R_f^T R_N) (rad^-2), ``w_velocity``
    on the terminal twist, ``w_rcm`` the paper's w_s (mm^-2), and the effort
    matrix R = diag(1/m^2, L^2/J_i^2) so that effort is acceleration, the
    angular part as seen ``lever_arm_mm`` from the tip.  ``mass`` and
    ``inertia`` are the paper's m and J_1..3.
    """

    def __init__(self, n_traj: int = 64, mass: float = 1.0, inertia=(1.0, 1.0, 1.0), w_position: float = 1e6,
                 w_orientation: float = 4e8, w_velocity: float = 1e8, w_rcm: float = 1e7, lever_arm_mm: float = 20.0,
                 solver: str = "fatrop", max_iter: int = 100, mpc_max_iter: int = 10, tol: float = 1e-6,
                 min_duration_s: float = 0.1):
        if int(n_traj) != n_traj or n_traj < 2:
            raise ValueError(f"n_traj must be an integer >= 2, got {n_traj!r}")
        inertia = _vector(inertia, "inertia")
        for name, value in [("mass", mass), ("w_position", w_position), ("w_orientation", w_orientation),
                            ("w_velocity", w_velocity), ("w_rcm", w_rcm), ("lever_arm_mm", lever_arm_mm),
                            ("tol", tol), ("min_duration_s", min_duration_s), ("inertia", inertia.min())]:
            if not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if solver not in ("fatrop", "ipopt"):
            raise ValueError(f"solver must be 'fatrop' or 'ipopt', got {solver!r}")
        self.n = int(n_traj)
        self.mass, self.inertia = float(mass), inertia
        self.solver_name = solver
        self.max_iter, self.mpc_max_iter = int(max_iter), int(mpc_max_iter)
        self.min_duration_s = float(min_duration_s)
        self.effort = np.concatenate((np.full(3, 1 / mass**2), (lever_arm_mm / inertia) ** 2))
        self.weights = dict(position=w_position, orientation=w_orientation, velocity=w_velocity, rcm=w_rcm)
        self._build(tol)
        self._solver(self.max_iter)
        self._last: Problem | None = None  # the latest solve's problem and solution vector
        self._last_z: np.ndarray | None = None

    # -- problem --------------------------------------------------------------------------------

    def _build(self, tol: float) -> None:
        """The NLP over z = (x0, u0, x1, u1, ..., xN), interleaved for fatrop's structure detection."""
        n, h = self.n, 1.0 / self.n
        x_sym, u_sym = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        par = ca.SX.sym("par", NPAR)
        V0, p_goal, R_goal, p_rcm = par[0:6], par[6:9], ca.reshape(par[9:18], 3, 3), par[18:21]
        self.step = ca.Function("step", [x_sym, u_sym], [rigid_body_step(x_sym, u_sym, h, self.mass, self.inertia)])
        r = rcm_residual(x_sym, p_rcm)
        w = self.weights
        stage = h * (0.5 * ca.sumsqr(ca.sqrt(ca.DM(self.effort)) * u_sym) + w["rcm"] * ca.sumsqr(r))
        log_err = so3_log(R_goal.T @ ca.reshape(x_sym[3:12], 3, 3))
        terminal = 0.5 * (w["position"] * ca.sumsqr(x_sym[0:3] - p_goal) + w["orientation"] * ca.sumsqr(log_err)
                          + w["velocity"] * ca.sumsqr(x_sym[12:18])) + h * w["rcm"] * ca.sumsqr(r)
        self.stage_cost = ca.Function("stage_cost", [x_sym, u_sym, par], [stage])
        self.terminal_cost = ca.Function("terminal_cost", [x_sym, par], [terminal])

        xs = [ca.SX.sym(f"x{k}", NX) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}", NU) for k in range(n)]
        z = ca.vertcat(*[v for k in range(n) for v in (xs[k], us[k])], xs[n])
        x_init = ca.vertcat(ca.DM.zeros(3), ca.reshape(ca.DM.eye(3), 9, 1), V0)
        g = [xs[0] - x_init] + [xs[k + 1] - self.step(xs[k], us[k]) for k in range(n)]
        f = sum(self.stage_cost(xs[k], us[k], par) for k in range(n)) + self.terminal_cost(xs[n], par)
        nlp = {"x": z, "p": par, "f": f, "g": ca.vertcat(*g)}
        self._ng = NX * (n + 1)
        common = {"expand": True, "print_time": False, "calc_lam_p": False, "calc_lam_x": False}
        if self.solver_name == "fatrop":
            self._options = dict(common, structure_detection="auto", equality=[True] * self._ng,
                                 fatrop={"print_level": 0, "tol": tol, "mu_init": 1e-9})
        else:
            self._options = dict(common, ipopt={"print_level": 0, "tol": tol, "sb": "yes"})
        self._nlp, self._solvers = nlp, {}

    def _solver(self, max_iter: int) -> ca.Function:
        """The NLP solver capped at ``max_iter`` iterations (built on first use, then cached)."""
        if max_iter not in self._solvers:
            opts = dict(self._options)
            opts[self.solver_name] = dict(opts[self.solver_name], max_iter=max_iter)
            self._solvers[max_iter] = ca.nlpsol(f"rcm_ocp_{max_iter}", self.solver_name, self._nlp, opts)
        return self._solvers[max_iter]

    def objective(self, z: np.ndarray, prob: Problem) -> float:
        """The cost (paper eq. opt_ctrl, internal units) of the solution vector ``z`` of ``prob``."""
        X, U = self.split(z)
        return float(sum(self.stage_cost(X[k], U[k], prob.par) for k in range(self.n))
                     + self.terminal_cost(X[-1], prob.par))

    @property
    def solution(self) -> np.ndarray | None:
        """The latest solve's solution vector z = (x0, u0, ..., xN), internal units and start frame."""
        return self._last_z

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Solution vector -> states (N+1, 18) and inputs (N, 6)."""
        head = z[: self.n * (NX + NU)].reshape(self.n, NX + NU)
        return np.vstack((head[:, :NX], z[-NX:])), head[:, NX:]

    @staticmethod
    def _join(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return np.concatenate((np.hstack((X[:-1], U)).ravel(), X[-1]))

    # -- initial guesses ------------------------------------------------------------------------

    def cold_guess(self, prob: Problem) -> np.ndarray:
        """Smoothstep rest-to-rest interpolation of position and geodesic rotation (start frame)."""
        V0, p_goal, R_goal = prob.par[0:6], prob.par[6:9], prob.par[9:18].reshape(3, 3, order="F")
        tau = np.linspace(0.0, 1.0, self.n + 1)
        s, ds = 3 * tau**2 - 2 * tau**3, 6 * tau - 6 * tau**2
        phi = pin.log3(R_goal)
        X = np.zeros((self.n + 1, NX))
        for k in range(self.n + 1):
            R = pin.exp3(s[k] * phi)
            X[k, 0:3] = s[k] * p_goal
            X[k, 3:12] = R.ravel(order="F")
            X[k, 12:15] = R.T @ (ds[k] * p_goal)
            X[k, 15:18] = ds[k] * phi
        X[0, 12:18] = V0
        U = np.diff(X[:, 12:18], axis=0) * self.n * np.concatenate((np.full(3, self.mass), self.inertia))
        return self._join(X, U)

    def _nearest_elapsed(self, p0: np.ndarray) -> float:
        """Time (s) of the previous plan's state nearest the position ``p0``."""
        g_prev = self._last.g0
        p_world = g_prev.translation + (g_prev.rotation @ self.split(self._last_z)[0][:, 0:3].T).T / MM
        return self._last.duration_s * int(np.argmin(np.linalg.norm(p_world - p0, axis=1))) / self.n

    def _warm_guess(self, g0: pin.SE3, elapsed_s: float) -> np.ndarray:
        """The rest of the previous solution after ``elapsed_s``, moved into the new start frame and
        resampled onto the new grid (its internal time runs over that rest, whatever the new duration)."""
        g_prev, T_prev = self._last.g0, self._last.duration_s
        X, U = self.split(self._last_z)
        tau_prev = np.linspace(0.0, 1.0, self.n + 1)
        tau0 = min(elapsed_s / T_prev, 1.0)
        tau_new = tau0 + (1.0 - tau0) * tau_prev
        stretch = 1.0 - tau0  # d tau_prev / d tau_new: internal velocities scale with it, inputs with its square
        Xn = np.column_stack([np.interp(tau_new, tau_prev, X[:, i]) for i in range(NX)])
        Un = np.column_stack([np.interp(tau_new[:-1], tau_prev[:-1], U[:, i]) for i in range(NU)])
        Xn[:, 12:18] *= stretch
        Un *= stretch**2
        rel = g0.inverse() * g_prev
        Xn[:, 0:3] = rel.translation * MM + (rel.rotation @ Xn[:, 0:3].T).T
        Rs = rel.rotation @ Xn[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1)  # state holds R column-major
        Xn[:, 3:12] = Rs.transpose(0, 2, 1).reshape(-1, 9)
        return self._join(Xn, Un)

    # -- solving --------------------------------------------------------------------------------

    def problem(self, p0, R0, V0, p_goal, R_goal, p_rcm, duration_s: float) -> Problem:
        """Validate SI inputs (m, rad, m/s, rad/s, s) and pose them in the internal frame and units."""
        p0, p_goal, p_rcm = _vector(p0, "p0"), _vector(p_goal, "p_goal"), _vector(p_rcm, "p_rcm")
        R0, R_goal = _rotation(R0, "R0"), _rotation(R_goal, "R_goal")
        V0 = _vector(V0, "V0", 6)
        if not np.isfinite(duration_s) or not 0 < duration_s < 600:
            raise ValueError(f"duration_s must be in (0, 600) s, got {duration_s!r}")
        if np.linalg.norm(p_goal - p0) > 0.05:
            raise ValueError(f"p_goal is {np.linalg.norm(p_goal - p0) * 1e3:.1f} mm from p0: beyond the SHER's 50 mm reach")
        for name, point in [("p0", p0), ("p_goal", p_goal)]:
            if not 1e-3 <= np.linalg.norm(p_rcm - point) <= 0.1:
                raise ValueError(f"p_rcm must be 1-100 mm from {name}, got {np.linalg.norm(p_rcm - point) * 1e3:.3f} mm")
        angle = np.linalg.norm(pin.log3(R0.T @ R_goal))
        if angle > MAX_REORIENT_RAD:
            raise ValueError(f"R_goal is {np.rad2deg(angle):.1f} deg from R0: more than {np.rad2deg(MAX_REORIENT_RAD):.0f} deg")
        T = float(duration_s)
        V0_int = np.concatenate((V0[:3] * MM * T, V0[3:] * T))
        par = np.concatenate((V0_int, R0.T @ (p_goal - p0) * MM, (R0.T @ R_goal).ravel(order="F"),
                              R0.T @ (p_rcm - p0) * MM))
        return Problem(pin.SE3(R0, p0), T, par, p_goal, R_goal, p_rcm)

    def solve(self, p0, R0, V0, p_goal, R_goal, p_rcm, duration_s: float, *, warm_start: bool = True,
              max_iter: int | None = None, elapsed_s: float | None = None) -> Trajectory:
        """Plan from the pose (p0, R0) with body twist V0 to rest at (p_goal, R_goal) in ``duration_s``.

        SI inputs (m, rad/s).  With ``warm_start`` and a previous solve to the
        same goal and RCM point, the previous solution, shifted to the state
        nearest p0 (or to ``elapsed_s``), seeds the solver; otherwise a
        smoothstep interpolation does.  ``max_iter`` caps the iterations (default: the constructor's).
        """
        max_iter = self.max_iter if max_iter is None else max_iter
        if int(max_iter) != max_iter or max_iter < 1:
            raise ValueError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        prob = self.problem(p0, R0, V0, p_goal, R_goal, p_rcm, duration_s)
        last = self._last
        if warm_start and last is not None and np.allclose(last.p_goal, prob.p_goal, atol=1e-9) \
                and np.allclose(last.p_rcm, prob.p_rcm, atol=1e-9):
            elapsed = self._nearest_elapsed(prob.g0.translation) if elapsed_s is None else float(elapsed_s)
            z0 = self._warm_guess(prob.g0, elapsed)
            z0[:NX] = np.concatenate((np.zeros(3), np.eye(3).ravel(), prob.par[0:6]))  # x0 = (0, I, V0)
        else:
            z0 = self.cold_guess(prob)
        solver = self._solver(int(max_iter))
        t0 = time.perf_counter()
        sol = solver(x0=z0, p=prob.par, lbg=np.zeros(self._ng), ubg=np.zeros(self._ng))
        solve_ms = (time.perf_counter() - t0) * 1e3
        stats = solver.stats()
        z = np.array(sol["x"]).ravel()
        if not np.all(np.isfinite(z)):
            raise RuntimeError(f"{self.solver_name} returned a non-finite solution ({stats.get('return_status')})")
        self._last, self._last_z = prob, z
        return self.trajectory(z, prob, solve_ms, int(stats.get("iter_count", -1)), bool(stats.get("success", False)),
                               str(stats.get("return_status", "")))

    def replan(self, p0, R0, V0, *, elapsed_s: float | None = None, max_iter: int | None = None) -> Trajectory:
        """MPC re-plan from the measured state to the latest goal and RCM point (paper: MPC mode).

        The remaining time is the previous plan's duration less ``elapsed_s``
        (the time since that plan started, e.g. one control cycle), or less
        the time of its state nearest p0 when ``elapsed_s`` is None; at least
        ``min_duration_s``.  Warm-started, capped at ``mpc_max_iter`` iterations.
        """
        if self._last is None:
            raise ValueError("replan needs a previous solve() to take the goal and RCM point from")
        last = self._last
        elapsed = self._nearest_elapsed(_vector(p0, "p0")) if elapsed_s is None else float(elapsed_s)
        remaining = max(last.duration_s - elapsed, self.min_duration_s)
        return self.solve(p0, R0, V0, last.p_goal, last.R_goal, last.p_rcm, remaining, elapsed_s=elapsed,
                          max_iter=self.mpc_max_iter if max_iter is None else max_iter)

    def trajectory(self, z: np.ndarray, prob: Problem, solve_ms: float, iterations: int, success: bool,
                   status: str) -> Trajectory:
        """The solution vector ``z`` of ``prob`` as a :class:`Trajectory` in the world frame, SI units."""
        g0, T = prob.g0, prob.duration_s
        X, U = self.split(z)
        R = _project_so3(g0.rotation @ X[:, 3:12].reshape(-1, 3, 3).transpose(0, 2, 1))
        p = g0.translation + (g0.rotation @ X[:, 0:3].T).T / MM
        V = np.hstack((X[:, 12:15] / (MM * T), X[:, 15:18] / T))
        u = np.hstack((U[:, :3] / (MM * T**2), U[:, 3:] / T**2))
        return Trajectory(t=np.linspace(0.0, T, self.n + 1), p=p, R=R, V=V, u=u, p_rcm=prob.p_rcm.copy(),
                          solve_ms=solve_ms, iterations=iterations, success=success, status=status)


def _project_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrices (polar decomposition) of a stack (..., 3, 3) of near-rotations."""
    U, _, Vt = np.linalg.svd(M)
    D = np.ones(M.shape[:-1])
    D[..., 2] = np.linalg.det(U @ Vt)
    return (U * D[..., None, :]) @ Vt
