#!/usr/bin/env python3
"""Reference IK benchmark: pink (differential IK as a QP over pinocchio).

Compares against our Rust solver (`kin ik` / `kin bench-ik`) on the same robot
and the same kind of targets. Prints one JSON object on stdout.

Robot: libs/hp-core/robots/h1_2_inspire/h1_2.urdf, fixed base at `pelvis`,
reduced to the 7 left-arm joints (all others locked at 0), end effector
`L_hand_base_link`.

Tasks (as the HAT authors configure them, opentv PinkMotionControl):
  FrameTask("L_hand_base_link", position_cost=10, orientation_cost=1,
            lm_damping=1e-2, gain=0.5), PostureTask(cost=1e-3, target=neutral),
  DampingTask(cost=0.1) when available; dt = 1/60; pink's default limits
  (configuration + velocity limits from the model).

Measurements (numpy RNG seed 7, time.perf_counter, single-threaded):
  1. cold: 200 FK targets of random in-limit configurations, each solved from
     neutral until pos err <= 1 mm and rot err <= 1 deg, max 500 steps.
  2. warm: 2,000-target 60 Hz trajectory q(t) = mid + 0.25*(hi-lo)*sin(0.7 t + j),
     each solved warm from the previous solution, max 100 steps.
A "step" is one solve_ik + configuration.integrate_inplace(v, dt).

Rerun:
  python3 -m venv /tmp/venv-pink
  /tmp/venv-pink/bin/pip install pin==4.1.0 pin-pink qpsolvers quadprog numpy
  /tmp/venv-pink/bin/python scripts/bench_ik_pink.py            # from repo root
  (optional: --solver daqp|proxqp|..., --urdf PATH)
"""
import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
           "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from importlib.metadata import version  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
import pink  # noqa: E402
import qpsolvers  # noqa: E402
from pink import solve_ik  # noqa: E402
from pink.tasks import FrameTask, PostureTask  # noqa: E402

try:
    from pink.tasks import DampingTask  # noqa: E402
except ImportError:  # older pink
    DampingTask = None

ARM = [
    "left_shoulder_pitch_joint", "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint", "left_elbow_joint", "left_wrist_roll_joint",
    "left_wrist_pitch_joint", "left_wrist_yaw_joint",
]
EE = "L_hand_base_link"
DT = 1.0 / 60.0
POS_TOL = 1e-3
ROT_TOL = np.deg2rad(1.0)


def build_model(urdf):
    full = pin.buildModelFromUrdf(urdf)  # fixed base: root link `pelvis`
    lock = [full.getJointId(n) for n in full.names[1:] if n not in ARM]
    model = pin.buildReducedModel(full, lock, pin.neutral(full))
    assert [model.names[i] for i in range(1, model.njoints)] == ARM, model.names
    assert model.nq == 7 and model.nv == 7
    return model


def errors(model, data, fid, q, target):
    pin.framesForwardKinematics(model, data, q)
    cur = data.oMf[fid]
    pe = np.linalg.norm(target.translation - cur.translation)
    re = np.linalg.norm(pin.log3(cur.rotation.T @ target.rotation))
    return pe, re


def fk(model, data, fid, q):
    pin.framesForwardKinematics(model, data, q)
    return data.oMf[fid].copy()


def converge(configuration, tasks, frame_task, target, solver, max_steps,
             model, data, fid):
    """Iterate pink steps until within tolerance; returns (ok, steps)."""
    frame_task.set_target(target)
    for step in range(max_steps + 1):
        pe, re = errors(model, data, fid, configuration.q, target)
        if pe <= POS_TOL and re <= ROT_TOL:
            return True, step
        if step == max_steps:
            return False, step
        v = solve_ik(configuration, tasks, DT, solver=solver)
        configuration.integrate_inplace(v, DT)
    return False, max_steps


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser()
    ap.add_argument("--urdf", default=os.path.join(
        here, "..", "libs/hp-core/robots/h1_2_inspire/h1_2.urdf"))
    ap.add_argument("--solver", default=None)
    ap.add_argument("--cold", type=int, default=200)
    ap.add_argument("--warm", type=int, default=2000)
    args = ap.parse_args()

    solver = args.solver
    if solver is None:
        avail = qpsolvers.available_solvers
        solver = next((s for s in ("quadprog", "daqp", "proxqp") if s in avail),
                      avail[0])

    model = build_model(args.urdf)
    data = model.createData()
    fid = model.getFrameId(EE)
    lo = model.lowerPositionLimit.copy()
    hi = model.upperPositionLimit.copy()
    mid = 0.5 * (lo + hi)
    # Neutral (all zeros); clipped into limits so pink's safety check passes.
    q0 = np.clip(pin.neutral(model), lo, hi)

    frame_task = FrameTask(EE, position_cost=10.0, orientation_cost=1.0,
                           lm_damping=1e-2, gain=0.5)
    posture_task = PostureTask(cost=1e-3)
    posture_task.set_target(q0)
    tasks = [frame_task, posture_task]
    if DampingTask is not None:
        tasks.append(DampingTask(cost=0.1))

    rng = np.random.default_rng(7)

    # 1. cold solves
    targets = [fk(model, data, fid, rng.uniform(lo, hi)) for _ in range(args.cold)]
    ok_n = 0
    steps_all = []
    steps_ok = []
    t0 = time.perf_counter()
    for tgt in targets:
        conf = pink.Configuration(model, data, q0.copy())
        ok, steps = converge(conf, tasks, frame_task, tgt, solver, 500,
                             model, data, fid)
        ok_n += ok
        steps_all.append(steps)
        if ok:
            steps_ok.append(steps)
    t_cold = time.perf_counter() - t0
    cold = {
        "targets": args.cold,
        "max_steps": 500,
        "success_rate": ok_n / args.cold,
        "mean_steps_all": float(np.mean(steps_all)),
        "mean_steps_successful": float(np.mean(steps_ok)) if steps_ok else None,
        "total_steps": int(np.sum(steps_all)),
        "wall_s": t_cold,
        "solves_per_s": args.cold / t_cold,
        "steps_per_s": float(np.sum(steps_all)) / t_cold,
    }

    # 2. warm tracking
    j = np.arange(model.nq)
    traj = []
    for k in range(args.warm):
        t = k / 60.0
        q = mid + 0.25 * (hi - lo) * np.sin(0.7 * t + j)
        traj.append(fk(model, data, fid, q))
    conf = pink.Configuration(model, data, q0.copy())
    ok_n = 0
    steps_all = []
    t0 = time.perf_counter()
    for tgt in traj:
        ok, steps = converge(conf, tasks, frame_task, tgt, solver, 100,
                             model, data, fid)
        ok_n += ok
        steps_all.append(steps)
    t_warm = time.perf_counter() - t0
    warm = {
        "targets": args.warm,
        "max_steps": 100,
        "success_rate": ok_n / args.warm,
        "mean_steps_per_target": float(np.mean(steps_all)),
        "total_steps": int(np.sum(steps_all)),
        "wall_s": t_warm,
        "targets_per_s": args.warm / t_warm,
        "steps_per_s": float(np.sum(steps_all)) / t_warm if t_warm > 0 else None,
    }

    print(json.dumps({
        "bench": "pink differential IK, h1_2 left arm (7 dof)",
        "solver": solver,
        "pink": version("pin-pink"),
        "pinocchio": pin.__version__,
        "qpsolvers": qpsolvers.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "tasks": [type(t).__name__ for t in tasks],
        "damping_task": DampingTask is not None,
        "dt": DT,
        "tolerance": {"pos_m": POS_TOL, "rot_deg": 1.0},
        "seed": 7,
        "cold": cold,
        "warm": warm,
    }, indent=2))


if __name__ == "__main__":
    main()
