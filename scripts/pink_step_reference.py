#!/usr/bin/env python3
"""Single differential-IK steps of pink, configured as HAT's arm controller: a fixture for the Rust IK.

Writes ``tests/data/retarget/pink_steps.json``. The file is deterministic: a rerun gives a
byte-identical file (keys sorted, Python's shortest round-trip float ``repr``, no timestamps, no
absolute paths; checked with sha256 over two runs).

How to rerun (Python 3.11.7, PyPI only, nothing downloaded at run time). The venv is the one of
``scripts/bench_retarget.py`` (pin 4.1.0, numpy 2.4.6, ...) plus::

    /tmp/venv-dex/bin/pip install pin-pink==4.4.0 qpsolvers==4.13.0 proxsuite==0.8.0 quadprog==0.1.14
    cd <repo root>
    /tmp/venv-dex/bin/python scripts/pink_step_reference.py [--shared /work/shared] [--out PATH]

The versions are asserted at start-up (``PINNED``).

What is run
-----------
Model: exactly ``scripts/bench_retarget.py``'s ``build_arm`` (imported from that file):
``assets/robots/h1_inspire_hat/h1_inspire.urdf`` (under ``--shared``; sha256 in the JSON),
``pinocchio.buildModelFromUrdf`` (fixed base, root link ``pelvis``: every pose is in the pelvis
frame), ``buildReducedModel`` to one side's 7 arm joints, all other joints locked at 0. End frame
``L_hand_base_link`` / ``R_hand_base_link``.

pink (HAT's ``opentv PinkMotionControl``, ``/work/shared/reference/hat-reference.md`` 5.1):
``FrameTask(<L|R>_hand_base_link, position_cost=10, orientation_cost=1, lm_damping=1e-2,
gain=0.5)``, ``PostureTask(cost=1e-3)`` with target q* = 0, ``DampingTask(cost=0.1)``,
``dt = 1/60``, ``solve_ik(conf, tasks, dt, solver="quadprog", limits=[ConfigurationLimit(model,
config_limit_gain=0.5)])`` (pink's default Tikhonov ``damping=1e-12``, qpsolvers' default solver
settings, ``safety_break=True``), then ``q = pin.integrate(model, q, v * dt)`` (=
``Configuration.integrate_inplace``).

No URDF velocity limit: when ``solve_ik`` is called with ``limits=None`` pink uses
``[model.configuration_limit, model.velocity_limit]`` (attributes that ``pink.Configuration``
attaches to the pinocchio model: ``ConfigurationLimit(model)`` with gain 0.5 and
``VelocityLimit(model)`` = ``|v| <= model.velocityLimit``, the URDF ``velocity`` attributes). Passing
the explicit list ``limits=[ConfigurationLimit(model, config_limit_gain=0.5)]`` replaces that
default, so the ``VelocityLimit`` is not in the QP. It WOULD bind here: in steps 0..2 of each side (the start-up
from q = 0) |v| reaches up to 5.3x the URDF ``velocity`` (9 .. 31.4 rad/s), see
``checks.urdf_velocity_limit_would_bind_steps`` and ``checks.max_abs_v_over_urdf_velocity_limit``;
from step 3 on it is inactive, so a solver that keeps it differs from this fixture only there. No clip of v is applied after the QP: quadprog
meets the bounds to round-off (``checks.max_bound_violation_v_rad_s``).

Per side (left, right): q = 0 before target 0, then ONE step per target for the first 60 targets of
``tests/data/retarget/arm_targets.json`` (one target per 60 Hz tick; the authors' input filters and
output low-pass ``interp(q_prev, q, 0.5)`` are NOT applied; the q fed to step k+1 is step k's
``q_after``). The same QP (same ``q_before``, same target) is also solved by ``proxqp``
(``solver="proxqp"``, qpsolvers' defaults) for comparison: ``v_proxqp`` per step, the trajectory
always follows the quadprog solution. proxqp stops at its default tolerance (eps_abs 1e-5 on
Delta_q), so ``v_proxqp`` differs from the exact ``v`` by up to ~2.5e-3 rad/s
(``checks.max_abs_v_proxqp_minus_quadprog``); quadprog is exact to round-off and is the reference.

Numpy check: every recorded step is recomputed from the formulas in ``formulas`` (plain numpy;
pinocchio only for FK, the LOCAL frame Jacobian, log6 and Jlog6), the QP solved with
``quadprog.solve_qp`` directly, and ``checks.numpy_vs_pink_max_abs_v`` = max |v_numpy - v_pink|.

Per-step fields (``sides.<side>.steps[k]``)
-------------------------------------------
``k``; ``q_before`` (7, rad); ``target_position`` (3, m) and ``target_rotation`` (9, row-major) of
the hand-base frame in the pelvis frame (= ``arm_targets.json`` frame k); ``pose_before_position`` /
``pose_before_rotation`` (FK of ``q_before``); ``frame_error`` (6): pink's FrameTask error at
``q_before``, BEFORE the gain: ``log6(T_0b^-1 T_0t)`` = body twist in the current hand-base frame
b, LINEAR FIRST ``[v_x, v_y, v_z, w_x, w_y, w_z]``; ``v`` (7, rad/s, quadprog = the QP solution
Delta_q divided by dt); ``q_after`` (7) = ``pin.integrate(q_before, v dt)``; ``v_lower`` /
``v_upper`` (7): the bounds ``0.5 (lower - q)/dt``, ``0.5 (upper - q)/dt`` (rad/s);
``active_lower`` / ``active_upper``: joint indices with ``|v - bound| < 1e-9`` rad/s;
``bound_active``: any of them; ``pos_err_after_m`` = ``||p_target - p(q_after)||``,
``ori_err_after_rad`` = ``||log3(R(q_after)^T R_target)||``; ``v_proxqp`` (7) and
``max_abs_v_proxqp_minus_quadprog``. ``sides.<side>.step0_debug`` holds every intermediate of
step 0 (J_b, Jlog6, J, W, e, mu, H, c, G, h).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
           "VECLIB_MAXIMUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import hashlib  # noqa: E402
import importlib.metadata as md  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
BENCH = REPO / "scripts" / "bench_retarget.py"
TARGETS = REPO / "tests" / "data" / "retarget" / "arm_targets.json"
OUT = REPO / "tests" / "data" / "retarget" / "pink_steps.json"

PINNED = {"pin-pink": "4.4.0", "pin": "4.1.0", "qpsolvers": "4.13.0", "proxsuite": "0.8.0",
          "quadprog": "0.1.14", "numpy": "2.4.6"}
SIDES = ("left", "right")
N_STEPS = 60
DT = 1.0 / 60.0
POS_COST, ORI_COST, LM_DAMPING, GAIN = 10.0, 1.0, 1e-2, 0.5
POSTURE_COST, DAMPING_COST = 1e-3, 0.1
CONFIG_LIMIT_GAIN = 0.5
TIKHONOV = 1e-12  # solve_ik's default `damping`
ACTIVE_TOL = 1e-9  # rad/s

FORMULAS = {
    "notation": (
        "q in R^7 (rad), nv = 7, Delta_q = v*dt is the QP variable, v in rad/s. T_0b = pose of the "
        "hand-base frame b in the pelvis/world frame 0 at q (pinocchio FK); T_0t = target pose. "
        "log6/exp6/Jlog6 are pinocchio's SE(3) maps with the motion vector ordered LINEAR FIRST "
        "[v; w]. W = diag(cost) (the cost itself, NOT its square root)."
    ),
    "task_objective_generic": (
        "pink Task.compute_qp_objective: J = compute_jacobian(q), e = compute_error(q), "
        "W = diag(cost) (scalar cost -> cost*I), alpha = gain, lambda = lm_damping; "
        "WJ = W J; We = W (-alpha e); mu = lambda * (We . We) = lambda * alpha^2 * sum_i cost_i^2 e_i^2; "
        "H_task = (WJ)^T (WJ) + mu I_nv = J^T W^2 J + mu I; c_task = -(We)^T (WJ) = alpha J^T W^2 e. "
        "This is 1/2 ||J Delta_q + alpha e||_W^2 (up to a constant) plus 1/2 mu ||Delta_q||^2."
    ),
    "frame_task": (
        "FrameTask(frame, position_cost=10, orientation_cost=1, lm_damping=1e-2, gain=0.5): "
        "cost = [10,10,10,1,1,1] (linear first), so W^2 = diag(100,100,100,1,1,1). "
        "e(q) = log6(T_0b^-1 * T_0t).vector = body twist of the target seen from b, expressed in the "
        "LOCAL hand-base frame b, linear first (pink: transform_frame_to_world.actInv(target) then pin.log). "
        "J(q) = -Jlog6(T_0t^-1 * T_0b) @ J_b(q), with J_b = pin.getFrameJacobian(model, data, fid, LOCAL) "
        "(6x7, linear rows first, body velocity of b in b) after computeJointJacobians + "
        "updateFramePlacements; note Jlog6 is evaluated at T_tb = T_0t^-1 T_0b = exp(-e), the inverse "
        "of the transform whose log is e. Jlog6(M) = Jexp6(log6(M))^-1 (right Jacobian of SE(3) exp, "
        "inverted; checks.jlog6_times_jexp6_minus_identity_max). Block form (linear first; "
        "checks.jlog6_block_form_max_abs): Jlog6(M) = [[A, -A Q A], [0, A]] with A = Jlog3(w), "
        "w = angular part of log6(M) "
        "(here w = -e[3:6]), Jlog3(w) = I + 1/2 [w]x + (1/th^2 - (1 + cos th)/(2 th sin th)) [w]x^2, "
        "th = |w|, and Q = top-right 3x3 block of Jexp6(log6(M)). "
        "mu_frame = 1e-2 * 0.5^2 * (100 (e_0^2+e_1^2+e_2^2) + e_3^2+e_4^2+e_5^2). "
        "H_frame = J^T W^2 J + mu_frame I_7; c_frame = 0.5 J^T W^2 e."
    ),
    "posture_task": (
        "PostureTask(cost=1e-3), target q* = 0, gain 1, lm_damping 0: "
        "e(q) = pin.difference(model, q*, q) = q - q* (all joints revolute; NB: pink's docstring says "
        "q* (-) q, the code computes q - q*); J = I_7. "
        "H_posture = 1e-6 I_7; c_posture = 1e-6 (q - q*) = 1e-6 q."
    ),
    "damping_task": (
        "DampingTask(cost=0.1) = JointVelocityTask with gain 1, lm_damping 0 and error e = 0 (7 zeros), "
        "J = I_7: H_damping = 0.01 I_7; c_damping = 0."
    ),
    "tikhonov": "solve_ik(damping=1e-12) default: H += 1e-12 I_7.",
    "qp": (
        "pink build_ik: minimize over Delta_q (= v*dt, NOT v): 1/2 Delta_q^T H Delta_q + c^T Delta_q "
        "subject to G Delta_q <= h; H = 1e-12 I + H_frame + H_posture + H_damping (summed in this "
        "order: Tikhonov, FrameTask, PostureTask, DampingTask), c = c_frame + c_posture + c_damping; "
        "i.e. H = J^T W^2 J + (mu_frame + 1e-6 + 0.01 + 1e-12) I, c = 0.5 J^T W^2 e + 1e-6 q. "
        "v = Delta_q / dt with dt = 1/60. Then q_next = pin.integrate(model, q, v*dt) = q + Delta_q "
        "(revolute joints)."
    ),
    "inequalities": (
        "Only pink's ConfigurationLimit(model, config_limit_gain=0.5) (all 7 joints have limits): "
        "G = [I_7; -I_7] (14x7), h = [0.5 (q_max - q); -0.5 (q_min - q)] "
        "(pin.difference(q, q_max) = q_max - q), i.e. 0.5 (q_min - q) <= Delta_q <= 0.5 (q_max - q), "
        "equivalently v in [0.5 (q_min - q)/dt, 0.5 (q_max - q)/dt]. q_min/q_max = "
        "model.lower/upperPositionLimit (URDF limits, sides.<side>.lower/upper). No velocity-limit rows, "
        "no equality constraints."
    ),
    "solver": (
        "qpsolvers -> quadprog.solve_qp(P=H, a=-c, C=-G^T, b=-h, meq=0) (Goldfarb-Idnani, "
        "minimizes 1/2 x^T H x - a^T x s.t. C^T x >= b). The QP is strictly convex (H >= 0.01 I), so "
        "its solution is unique; any exact QP solver reproduces v."
    ),
}


def load_bench():
    spec = importlib.util.spec_from_file_location("bench_retarget", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def fl(a) -> list:
    return [float(x) for x in np.asarray(a).ravel()]


def mat(a) -> list:
    return [[float(x) for x in row] for row in np.asarray(a)]


def numpy_step(pin, quadprog, model, data, fid, q, tgt):
    """One step from FORMULAS, numpy only (pinocchio: FK, LOCAL Jacobian, log6, Jlog6)."""
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    T0b = data.oMf[fid]
    Jb = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL)
    e = pin.log6(T0b.inverse() * tgt).vector
    J = -pin.Jlog6(tgt.inverse() * T0b) @ Jb
    w2 = np.array([POS_COST] * 3 + [ORI_COST] * 3) ** 2
    mu = LM_DAMPING * GAIN**2 * float(np.sum(w2 * e * e))
    H = J.T @ (w2[:, None] * J) + (mu + POSTURE_COST**2 + DAMPING_COST**2 + TIKHONOV) * np.eye(7)
    c = GAIN * J.T @ (w2 * e) + POSTURE_COST**2 * (q - 0.0)
    lo = CONFIG_LIMIT_GAIN * (model.lowerPositionLimit - q)
    hi = CONFIG_LIMIT_GAIN * (model.upperPositionLimit - q)
    # quadprog: min 1/2 x^T H x - a^T x  s.t.  C^T x >= b ; rows: -x >= -hi, x >= lo
    C = np.hstack([-np.eye(7), np.eye(7)])
    b = np.concatenate([-hi, lo])
    x = quadprog.solve_qp(H, -c, C, b, 0)[0]
    return x / DT


def run(shared: Path) -> dict:
    import pinocchio as pin
    import pink
    import quadprog
    from pink import build_ik, solve_ik
    from pink.limits import ConfigurationLimit
    from pink.tasks import DampingTask, FrameTask, PostureTask

    vers = {k: md.version(k) for k in PINNED}
    assert vers == PINNED, vers
    bench = load_bench()
    tdoc = json.loads(TARGETS.read_text())
    assert tdoc["urdf"]["sha256"] == sha256(shared / tdoc["urdf"]["path"]), "URDF changed"

    checks = {"numpy_vs_pink_max_abs_v": 0.0, "max_abs_v_proxqp_minus_quadprog": 0.0,
              "max_bound_violation_v_rad_s": 0.0, "urdf_velocity_limit_would_bind": False,
              "max_abs_v_over_urdf_velocity_limit": 0.0, "jlog6_times_jexp6_minus_identity_max": 0.0,
              "pink_H_c_vs_formula_max_abs": 0.0, "steps_with_bound_active": 0,
              "urdf_velocity_limit_would_bind_steps": {},
              "jlog6_block_form_max_abs": 0.0}
    sides = {}
    for side in SIDES:
        model = bench.build_arm(shared, side)
        data = model.createData()
        ndata = model.createData()
        link = bench.EE[side]
        fid = model.getFrameId(link)
        ts = tdoc["sides"][side]
        assert ts["joint_names"] == bench.arm_joints(side) and ts["link"] == link
        lo, hi = model.lowerPositionLimit.copy(), model.upperPositionLimit.copy()
        assert fl(lo) == ts["lower"] and fl(hi) == ts["upper"]
        q0 = np.zeros(7)
        frame_task = FrameTask(link, position_cost=POS_COST, orientation_cost=ORI_COST,
                               lm_damping=LM_DAMPING, gain=GAIN)
        posture = PostureTask(cost=POSTURE_COST)
        posture.set_target(q0)
        tasks = [frame_task, posture, DampingTask(cost=DAMPING_COST)]
        climit = ConfigurationLimit(model, config_limit_gain=CONFIG_LIMIT_GAIN)
        assert list(climit.indices) == list(range(7))
        limits = [climit]  # explicit list: pink's default VelocityLimit is NOT added
        conf = pink.Configuration(model, data, q0.copy())
        vmax = model.velocityLimit.copy()
        steps = []
        debug = None
        for k in range(N_STEPS):
            R = np.array(ts["rotation"][k], dtype=np.float64).reshape(3, 3)
            p = np.array(ts["position"][k], dtype=np.float64)
            tgt = pin.SE3(R, p)
            frame_task.set_target(tgt)
            q = conf.q.copy()
            T0b = conf.get_transform_frame_to_world(link)
            e = frame_task.compute_error(conf)
            v = solve_ik(conf, tasks, DT, solver="quadprog", limits=limits)
            v_px = solve_ik(conf, tasks, DT, solver="proxqp", limits=limits)
            # the QP pink built, compared with the formulas
            prob = build_ik(conf, tasks, DT, limits=limits)
            Jb = conf.get_frame_jacobian(link)
            Jl = pin.Jlog6(tgt.actInv(T0b))
            J = frame_task.compute_jacobian(conf)
            w2 = np.array([POS_COST] * 3 + [ORI_COST] * 3) ** 2
            mu = LM_DAMPING * GAIN**2 * float(np.sum(w2 * e * e))
            Hf = J.T @ (w2[:, None] * J) + (mu + POSTURE_COST**2 + DAMPING_COST**2 + TIKHONOV) * np.eye(7)
            cf = GAIN * J.T @ (w2 * e) + POSTURE_COST**2 * q
            checks["pink_H_c_vs_formula_max_abs"] = max(
                checks["pink_H_c_vs_formula_max_abs"], float(np.abs(prob.P - Hf).max()),
                float(np.abs(prob.q - cf).max()))
            Gf = np.vstack([np.eye(7), -np.eye(7)])
            hf = np.concatenate([CONFIG_LIMIT_GAIN * (hi - q), -CONFIG_LIMIT_GAIN * (lo - q)])
            assert prob.A is None and np.array_equal(prob.G, Gf) and np.allclose(prob.h, hf, rtol=0, atol=1e-15)
            jj = Jl @ pin.Jexp6(pin.log6(tgt.actInv(T0b)))
            checks["jlog6_times_jexp6_minus_identity_max"] = max(
                checks["jlog6_times_jexp6_minus_identity_max"], float(np.abs(jj - np.eye(6)).max()))
            w = pin.log6(tgt.actInv(T0b)).angular
            th = float(np.linalg.norm(w))
            S = pin.skew(w)
            A = np.eye(3) + 0.5 * S + (1.0 / th**2 - (1.0 + np.cos(th)) / (2.0 * th * np.sin(th))) * S @ S
            Q = pin.Jexp6(pin.log6(tgt.actInv(T0b)))[:3, 3:]
            Jblk = np.block([[A, -A @ Q @ A], [np.zeros((3, 3)), A]])
            checks["jlog6_block_form_max_abs"] = max(checks["jlog6_block_form_max_abs"],
                                                     float(np.abs(Jblk - Jl).max()))
            if k == 0:
                debug = {
                    "J_b_local": mat(Jb), "Jlog6_T_tb": mat(Jl), "J_frame": mat(J),
                    "frame_error": fl(e), "mu_frame": mu, "W_diag": [POS_COST] * 3 + [ORI_COST] * 3,
                    "H": mat(prob.P), "c": fl(prob.q), "G": mat(prob.G), "h": fl(prob.h),
                    "Delta_q": fl(v * DT),
                }
            v_np = numpy_step(pin, quadprog, model, ndata, fid, q, tgt)
            checks["numpy_vs_pink_max_abs_v"] = max(checks["numpy_vs_pink_max_abs_v"],
                                                    float(np.abs(v_np - v).max()))
            vlo = CONFIG_LIMIT_GAIN * (lo - q) / DT
            vhi = CONFIG_LIMIT_GAIN * (hi - q) / DT
            checks["max_bound_violation_v_rad_s"] = max(
                checks["max_bound_violation_v_rad_s"], float(np.max(v - vhi)), float(np.max(vlo - v)), 0.0)
            act_lo = [int(i) for i in np.nonzero(np.abs(v - vlo) < ACTIVE_TOL)[0]]
            act_hi = [int(i) for i in np.nonzero(np.abs(v - vhi) < ACTIVE_TOL)[0]]
            checks["steps_with_bound_active"] += int(bool(act_lo or act_hi))
            ratio = float(np.max(np.abs(v) / vmax))
            checks["max_abs_v_over_urdf_velocity_limit"] = max(checks["max_abs_v_over_urdf_velocity_limit"], ratio)
            checks["urdf_velocity_limit_would_bind"] |= ratio >= 1.0
            if ratio >= 1.0:
                checks["urdf_velocity_limit_would_bind_steps"].setdefault(side, []).append(k)
            dpx = float(np.abs(v_px - v).max())
            checks["max_abs_v_proxqp_minus_quadprog"] = max(checks["max_abs_v_proxqp_minus_quadprog"], dpx)
            conf.integrate_inplace(v, DT)
            q_after = conf.q.copy()
            assert np.array_equal(q_after, pin.integrate(model, q, v * DT))
            pe, oe = bench.arm_errors(pin, model, ndata, fid, q_after, tgt)
            steps.append({
                "k": k,
                "q_before": fl(q),
                "target_position": fl(p),
                "target_rotation": fl(R),
                "pose_before_position": fl(T0b.translation),
                "pose_before_rotation": fl(T0b.rotation),
                "frame_error": fl(e),
                "v": fl(v),
                "q_after": fl(q_after),
                "v_lower": fl(vlo),
                "v_upper": fl(vhi),
                "active_lower": act_lo,
                "active_upper": act_hi,
                "bound_active": bool(act_lo or act_hi),
                "pos_err_after_m": pe,
                "ori_err_after_rad": oe,
                "v_proxqp": fl(v_px),
                "max_abs_v_proxqp_minus_quadprog": dpx,
            })
        sides[side] = {
            "joint_names": bench.arm_joints(side),
            "link": link,
            "lower": fl(lo),
            "upper": fl(hi),
            "urdf_velocity_limit_not_used": fl(vmax),
            "step0_debug": debug,
            "steps": steps,
        }
    assert "torch" not in sys.modules
    return {
        "generator": "scripts/pink_step_reference.py",
        "targets": "tests/data/retarget/arm_targets.json, frames 0..59 per side (one per 60 Hz tick)",
        "urdf": {"path": bench.URDF_H1, "sha256": sha256(shared / bench.URDF_H1)},
        "root_link": bench.ROOT_LINK,
        "locked_joints": "all joints except the 7 of the side's arm, at 0",
        "config": {
            "frame_task": {"position_cost": POS_COST, "orientation_cost": ORI_COST, "lm_damping": LM_DAMPING,
                           "gain": GAIN},
            "posture_task": {"cost": POSTURE_COST, "target_q": [0.0] * 7, "gain": 1.0, "lm_damping": 0.0},
            "damping_task": {"cost": DAMPING_COST},
            "tikhonov_damping": TIKHONOV,
            "dt": DT,
            "config_limit_gain": CONFIG_LIMIT_GAIN,
            "limits": "[ConfigurationLimit(model, config_limit_gain=0.5)] passed explicitly; no VelocityLimit",
            "solver": "quadprog (trajectory), proxqp (same QP, comparison only; qpsolvers defaults)",
            "start": "q = 0 before step 0 of each side; step k+1 starts from step k's q_after",
            "filters": "none (no input LPSE3 filters, no output low-pass)",
            "active_tol_rad_s": ACTIVE_TOL,
        },
        "conventions": {
            "units": "m, rad, rad/s",
            "frame": "all poses in the pelvis frame (fixed base)",
            "rotation_layout": "3x3 row-major flattened (R[0][0], R[0][1], R[0][2], R[1][0], ...)",
            "frame_error": "pink FrameTask.compute_error at q_before, before the gain: log6(T_0b^-1 T_0t), "
                           "body twist in the current hand-base frame, linear first [vx,vy,vz,wx,wy,wz]",
            "v": "QP solution Delta_q / dt (rad/s); q_after = pin.integrate(q_before, v*dt)",
            "errors_after": "pos_err_after_m = ||p_t - p(q_after)||, ori_err_after_rad = ||log3(R(q_after)^T R_t)||",
            "matrices": "lists of rows",
        },
        "formulas": FORMULAS,
        "checks": checks,
        "versions": {"python": platform.python_version(), **{k: md.version(k) for k in PINNED}},
        "sides": sides,
    }


def dump(doc: dict) -> str:
    """Sorted keys; top levels pretty, one line per step / per debug entry."""
    def enc(o):
        return json.dumps(o, sort_keys=True, separators=(",", ":"))

    out = ["{"]
    keys = sorted(doc)
    for i, k in enumerate(keys):
        comma = "," if i < len(keys) - 1 else ""
        if k != "sides":
            out.append(f" {json.dumps(k)}: {json.dumps(doc[k], sort_keys=True, indent=None)}{comma}")
            continue
        out.append(' "sides": {')
        for j, side in enumerate(SIDES):
            s = doc["sides"][side]
            out.append(f'  "{side}": {{')
            sk = sorted(s)
            for m, key in enumerate(sk):
                c2 = "," if m < len(sk) - 1 else ""
                if key == "steps":
                    out.append('   "steps": [')
                    out.append(",\n".join("    " + enc(st) for st in s["steps"]))
                    out.append(f"   ]{c2}")
                elif key == "step0_debug":
                    dk = sorted(s[key])
                    out.append('   "step0_debug": {')
                    out.append(",\n".join(f"    {json.dumps(d)}: {enc(s[key][d])}" for d in dk))
                    out.append(f"   }}{c2}")
                else:
                    out.append(f"   {json.dumps(key)}: {enc(s[key])}{c2}")
            out.append("  }" + ("," if j < len(SIDES) - 1 else ""))
        out.append(" }" + comma)
    out.append("}")
    text = "\n".join(out) + "\n"
    assert json.loads(text) == json.loads(json.dumps(doc)), "dump mismatch"
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(os.environ.get("HP_SHARED", "/work/shared")))
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    doc = run(args.shared)
    text = dump(doc)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out} ({len(text)} bytes) sha256 {hashlib.sha256(text.encode()).hexdigest()}",
          file=sys.stderr)
    print(json.dumps(doc["checks"], sort_keys=True), file=sys.stderr)


if __name__ == "__main__":
    main()
