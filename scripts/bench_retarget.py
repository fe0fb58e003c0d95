#!/usr/bin/env python3
"""Reference (Python) side of the ``retarget`` benchmark: pink arm IK and dex_retargeting hands.

Two subcommands:

``targets``  writes ``tests/data/retarget/arm_targets.json``: deterministic arm targets (see
             "Arm targets" below). Two runs give byte-identical files (checked with sha256).
``bench``    runs three measurements, each in its OWN child process (``_part NAME``, started with
             ``subprocess.run([sys.executable, __file__, "_part", NAME, ...])``) so that the peak
             RSS reported is that part's alone, and prints ONE JSON line per measurement on stdout
             (diagnostics go to stderr)::

    {"bench": "retarget", "impl": "dex_retargeting", "what": "hands", ...}
    {"bench": "retarget", "impl": "pink", "what": "arms_exact", ...}
    {"bench": "retarget", "impl": "pink", "what": "arms_one_step", ...}

How to rerun (Python 3.11.7, PyPI only; nothing is downloaded at run time). The venv is the one
of ``scripts/hand_retarget_reference.py`` (see its docstring: dex_retargeting 0.5.0, torch 2.15.0,
six 1.17.0, pin 4.1.0, nlopt 2.11.0, numpy 2.4.6, pyyaml 6.0.5, lxml 6.2.1, anytree 2.13.0,
pytransform3d 3.18.0, scipy 1.17.1) plus pink and its QP backends::

    /tmp/venv-dex/bin/pip install pin-pink==4.4.0 qpsolvers==4.13.0 proxsuite==0.8.0 \\
        quadprog==0.1.14            # pulls loop-rate-limiters 1.2.0 (a pink dependency)
    cd <repo root>
    /tmp/venv-dex/bin/python scripts/bench_retarget.py targets [--shared /work/shared]
    /tmp/venv-dex/bin/python scripts/bench_retarget.py bench [--repeats 5] [--solver proxqp] \\
        [--parts hands,arms_exact,arms_one_step] [--shared /work/shared]

Threads: OMP/OpenBLAS/MKL/NumExpr/vecLib thread counts are set to 1 in the environment before
numpy is imported (children inherit it), and ``torch.set_num_threads(1)`` in the hands part.
Timing: ``time.perf_counter`` around the per-frame loop only (model building, fixture loading and
the warm-up are outside). Each part runs 1 untimed warm-up pass and then ``--repeats`` (default 5)
timed passes over the same frames, each pass starting from the same initial state; the reported
``frames_per_s`` is the median over the timed passes (``frames_per_s_all`` lists them). Accuracy
figures (errors, iterations, convergence) come from the warm-up pass; proxqp is not bit-reproducible
from pass to pass (q differs by ~1e-13 rad), so the arm parts report ``passes_same_iterations`` and
``passes_max_abs_q_diff_rad`` instead of asserting identity. Peak RSS:
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` (KiB on Linux) / 1024 at the end of the child, i.e.
the child's own high-water mark, interpreter and imports included. The pink children never import
torch (asserted via ``sys.modules``); the hands child must, because dex_retargeting imports torch.

Arm model (both parts of pink, and the targets)
-----------------------------------------------
``assets/robots/h1_inspire_hat/h1_inspire.urdf`` (relative to ``--shared``, sha256 in the JSON),
``pinocchio.buildModelFromUrdf`` (fixed base, root link ``pelvis``: every pose is in the pelvis
frame), reduced with ``buildReducedModel`` to ONE SIDE's 7 arm joints (every other joint, legs,
torso, other arm and all hand joints, locked at 0), end frame ``L_hand_base_link`` /
``R_hand_base_link``. Joints (URDF names, checked): ``{left,right}_shoulder_pitch_joint,
_shoulder_roll_joint, _shoulder_yaw_joint, _elbow_pitch_joint, _elbow_roll_joint,
_wrist_pitch_joint, _wrist_yaw_joint``. One reduced model per side, solved separately (the two
arms are kinematically independent with the torso locked; this is also how our Rust stage solves).
Errors: position ``||p_target - p(q)||`` (m), orientation ``||log3(R(q)^T R_target)||`` (rad).

Arm targets (``targets``)
--------------------------
Per side N = 200 frames, frame k at t = k / 50 s. Joint path, per joint j with limits [lo, hi],
r = hi - lo, c = (lo + hi) / 2::

    q_j(t) = c + sum_{i=1..3} A_ji sin(2 pi f_ji t + phi_ji),   sum_i A_ji = 0.36 r

with w_ji ~ U[0.2, 1], A_ji = 0.36 r w_ji / sum_i w_ji, f_ji ~ U[0.1, 0.5] Hz, phi_ji ~ U[0, 2 pi),
drawn from ``numpy.random.default_rng(SEED + side)`` (SEED = 20250323, left 0, right 1) in the
order w, f, phi, each of shape (7, 3). So |q_j - c| <= 0.36 r < 0.4 r: q stays inside
[lo + 10 % r, hi - 10 % r] (asserted). The joint values are rounded to 1e-9 rad (``round(x, 9)``,
to keep the file small) BEFORE the forward kinematics, so the stored ``q`` generate the stored
poses exactly (FK: ``pinocchio.framesForwardKinematics`` on the reduced model, float64). Pose =
translation (m) and 3x3 rotation, row-major, of the hand-base frame in the pelvis frame. All
amplitudes/frequencies/phases are stored too. Floats are Python's shortest round-trip ``repr``,
keys sorted, no timestamps, no absolute paths.

pink configuration (both arm parts)
------------------------------------
As the HAT authors' ``opentv PinkMotionControl`` (``/work/shared/reference/hat-reference.md``
section 5.1): ``FrameTask(hand_base_link, position_cost=10, orientation_cost=1, lm_damping=1e-2,
gain=G)``, ``PostureTask(cost=1e-3)`` with target = neutral q = 0 (inside all arm limits; the
authors' posture target is not documented, the Rust IK uses the same q = 0), ``DampingTask(cost=
0.1)``, ``dt = 1/60``, QP solver ``proxqp`` (proxsuite; the authors pick proxqp when available)
with qpsolvers' default settings, ``solve_ik(..., damping=1e-12)`` (pink's default). A "step" is
``v = solve_ik(conf, tasks, dt, limits=...)``, the clip below, then ``conf.integrate_inplace(v, dt)``.
Velocity limits: the authors' clamp ``v in [0.5 (lower - q)/dt, 0.5 (upper - q)/dt]`` is imposed
twice: (1) inside the QP, where it is EXACTLY pink's
``ConfigurationLimit(model, config_limit_gain=0.5)`` (``0.5 (q_max - q) >= dq >= 0.5 (q_min - q)``),
passed together with pink's ``VelocityLimit`` (``|v| <= model.velocityLimit`` = the URDF
``velocity`` attributes, 9 to 31.4 rad/s), i.e. pink's default limit set; and (2) by clipping the
returned v to that interval before ``integrate_inplace`` (hat-reference.md 5.1 lists the clamp as
a step of its own before the integration; read here as a clip of pink's output). The clip matters:
proxqp with qpsolvers' default tolerances meets the QP inequality only to about 1e-5 rad in dq
(``max_clamp_violation_dq_rad`` in the output is the largest pre-clip excess), and without the clip
the wrist pitch ends a few 1e-6 rad above its URDF limit, after which pink's ``solve_ik``
(``safety_break=True``) raises ``NotWithinConfigurationLimits``. Whether the authors keep the URDF
velocity limit is not known (it bounds a step to 0.15 .. 0.52 rad and never binds at convergence).
``--qp-eps X`` passes ``eps_abs=X, eps_rel=0`` to the QP solver (default: not passed);
``--solver quadprog`` is the other backend installed.
* ``arms_exact``: FrameTask gain 1.0. Per frame, warm-started from the previous frame's solution
  (frame 0 from q = 0, the Rust stage's neutral): check the errors, and while position error >= 1e-5
  m or orientation error >= 1e-4 rad take a step, at most 200 steps per frame. ``iterations`` of a
  frame = steps taken (0 if the warm start already meets the tolerance). Reported: frames/s (both
  arms, 400 frames per pass), fraction converged, median / mean / max iterations, steps/s, the
  max errors of the converged frames and the max |q - q_generating| (a 7-DoF arm is redundant and
  frame 0 starts from q = 0, so the converged q lies on a different point of the self-motion
  manifold than the generating joints: up to ~1.7 rad per joint at an exact pose; compare poses,
  not joints).
* ``arms_one_step``: the deployment controller: ONE step per frame with FrameTask gain 0.5 (as
  at 60 Hz), warm state carried along the trajectory (frame 0 from q = 0). The targets are
  consumed one per controller tick (the file's 50 Hz stamps are not resampled to 60 Hz; dt only
  enters through the velocity limits). The authors' input filters (LPSE3Filter on the wrist
  target) and output low-pass ``interp(q_prev, q, 0.5)`` are NOT applied: the state fed to the
  next step is pink's integrated q. Reported: frames/s and the position error (mm) of the end
  frame after each step: mean over all frames, mean over frames >= 50 (after the 1 s start-up
  transient from q = 0), p95, max; and the mean orientation error (rad).

Hands (``hands``)
-----------------
Exactly the optimizer of ``scripts/hand_retarget_reference.py``, imported from that file (its
``build_retargeting`` and constants: dex_retargeting ``VectorOptimizer`` via
``RetargetingConfig(type="vector").build()``, nlopt LD_SLSQP, ftol_abs 1e-6, HAT's 7 vectors,
per-vector scales, DexPilot projection with weight 200, weighted smooth-L1 beta 0.02, exact URDF
bounds, sorted link order, no low-pass). Input: the 49 + 49 frames' ``landmarks`` of
``tests/data/retarget/inspire_vectors.json``. Per pass: left hand 49 frames then right hand 49
frames, each hand warm-started from its previous frame's q* (frame 0 from the mid-range ``q_init``;
every pass restarts there). The timed work per frame is the target computation (human vectors,
scales, projection, weights) plus one ``SeqRetargeting.retarget`` call. The untimed warm-up pass's
q* are compared with the fixture's ``q_star`` (``max_abs_diff_vs_fixture_q_star``; 0.0 expected).
The oracle's 12-start restarts are not run.
"""

from __future__ import annotations

import os

for _v in (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import hashlib  # noqa: E402
import importlib.metadata as md  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
TARGETS = REPO / "tests" / "data" / "retarget" / "arm_targets.json"
HAND_FIXTURE = REPO / "tests" / "data" / "retarget" / "inspire_vectors.json"
HAND_SCRIPT = REPO / "scripts" / "hand_retarget_reference.py"
URDF_H1 = "assets/robots/h1_inspire_hat/h1_inspire.urdf"

SIDES = ("left", "right")
ARM_SUFFIXES = [
    "shoulder_pitch_joint",
    "shoulder_roll_joint",
    "shoulder_yaw_joint",
    "elbow_pitch_joint",
    "elbow_roll_joint",
    "wrist_pitch_joint",
    "wrist_yaw_joint",
]
EE = {"left": "L_hand_base_link", "right": "R_hand_base_link"}
ROOT_LINK = "pelvis"

N_FRAMES = 200
FPS = 50
SEED = 20250323
N_SINES = 3
AMP_TOTAL = 0.36  # fraction of the joint range: |q - mid| <= 0.36 r < 0.4 r
MARGIN = 0.10
FREQ_HZ = (0.1, 0.5)
WEIGHT_RANGE = (0.2, 1.0)
Q_DECIMALS = 9

DT = 1.0 / 60.0
POS_COST, ORI_COST, LM_DAMPING = 10.0, 1.0, 1e-2
POSTURE_COST, DAMPING_COST = 1e-3, 0.1
CONFIG_LIMIT_GAIN = 0.5
POS_TOL, ORI_TOL = 1e-5, 1e-4
MAX_ITERS = 200
GAIN_EXACT, GAIN_ONE_STEP = 1.0, 0.5
ONE_STEP_SKIP = 50  # frames excluded from the "steady" mean (1 s start-up from q = 0)


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def arm_joints(side: str) -> list[str]:
    return [f"{side}_{s}" for s in ARM_SUFFIXES]


def build_arm(shared: Path, side: str):
    """Reduced pinocchio model of one arm (7 joints), everything else locked at 0."""
    import pinocchio as pin

    full = pin.buildModelFromUrdf(str(shared / URDF_H1))
    assert full.frames[1].name == ROOT_LINK, full.frames[1].name
    joints = arm_joints(side)
    for n in joints:
        assert full.existJointName(n), n
    lock = [full.getJointId(n) for n in full.names[1:] if n not in joints]
    model = pin.buildReducedModel(full, lock, pin.neutral(full))
    assert [model.names[i] for i in range(1, model.njoints)] == joints, list(model.names)
    assert model.nq == 7 and model.nv == 7
    assert model.existFrame(EE[side])
    return model


def dump(obj, level=0) -> str:
    """Sorted keys; dicts pretty down to the per-side level, one line per row of a 2-D array."""
    ind = " " * (level + 1)
    if isinstance(obj, dict) and level < 3:
        items = [f"{ind}{json.dumps(k)}: {dump(obj[k], level + 1)}" for k in sorted(obj)]
        return "{\n" + ",\n".join(items) + "\n" + " " * level + "}"
    if isinstance(obj, list) and obj and isinstance(obj[0], list) and level >= 3:
        items = [ind + json.dumps(v, separators=(",", ":")) for v in obj]
        return "[\n" + ",\n".join(items) + "\n" + " " * level + "]"
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


# --------------------------------------------------------------------------- targets


def make_targets(shared: Path) -> dict:
    import pinocchio as pin

    sides = {}
    t = np.arange(N_FRAMES, dtype=np.float64) / FPS
    for si, side in enumerate(SIDES):
        model = build_arm(shared, side)
        data = model.createData()
        fid = model.getFrameId(EE[side])
        lo = model.lowerPositionLimit.copy()
        hi = model.upperPositionLimit.copy()
        r, c = hi - lo, 0.5 * (lo + hi)
        rng = np.random.default_rng(SEED + si)
        w = rng.uniform(*WEIGHT_RANGE, size=(7, N_SINES))
        f = rng.uniform(*FREQ_HZ, size=(7, N_SINES))
        phi = rng.uniform(0.0, 2.0 * np.pi, size=(7, N_SINES))
        amp = AMP_TOTAL * r[:, None] * w / w.sum(axis=1, keepdims=True)
        q = c[None, :] + np.einsum("ji,kji->kj", amp, np.sin(2.0 * np.pi * f[None] * t[:, None, None] + phi[None]))
        q = np.round(q, Q_DECIMALS)
        assert np.all(q >= lo + MARGIN * r) and np.all(q <= hi - MARGIN * r), side
        pos, rot = [], []
        for k in range(N_FRAMES):
            pin.framesForwardKinematics(model, data, q[k])
            m = data.oMf[fid]
            pos.append([float(v) for v in m.translation])
            rot.append([float(v) for v in np.asarray(m.rotation).ravel()])
        vel = np.diff(q, axis=0) * FPS
        sides[side] = {
            "joint_names": arm_joints(side),
            "link": EE[side],
            "lower": [float(v) for v in lo],
            "upper": [float(v) for v in hi],
            "path": {
                "center": [float(v) for v in c],
                "amplitude": [[float(v) for v in row] for row in amp],
                "frequency_hz": [[float(v) for v in row] for row in f],
                "phase_rad": [[float(v) for v in row] for row in phi],
                "seed": SEED + si,
            },
            "q": [[float(v) for v in row] for row in q],
            "position": pos,
            "rotation": rot,
            "max_abs_joint_speed_rad_s": float(np.abs(vel).max()),
        }
    return {
        "generator": "scripts/bench_retarget.py targets",
        "units": {"position": "m", "angles": "rad", "time": "s"},
        "frame": f"{ROOT_LINK} (URDF root, fixed base); pose of the hand-base link",
        "urdf": {"path": URDF_H1, "sha256": sha256(shared / URDF_H1)},
        "root_link": ROOT_LINK,
        "locked_joints": "all joints except the 7 of the side's arm, at 0",
        "n_frames": N_FRAMES,
        "fps": FPS,
        "time": "frame k at t = k / fps",
        "rotation_layout": "3x3 row-major (R[0][0], R[0][1], R[0][2], R[1][0], ...), hand-base axes in pelvis frame",
        "q_rounding": f"round(q, {Q_DECIMALS}) before FK; the stored q generate the stored poses exactly",
        "path_formula": "q_j(t) = center_j + sum_i amplitude_ji sin(2 pi frequency_hz_ji t + phase_rad_ji); "
        f"sum_i amplitude_ji = {AMP_TOTAL} (hi_j - lo_j), center = (lo + hi) / 2; "
        f"w ~ U{list(WEIGHT_RANGE)}, f ~ U{list(FREQ_HZ)} Hz, phase ~ U[0, 2pi) from "
        "numpy default_rng(seed) in that order, shape (7, 3); amplitude = total * w / sum(w)",
        "margin": f"q within [lo + {MARGIN} r, hi - {MARGIN} r], r = hi - lo",
        "versions": {"python": platform.python_version(), "pin": md.version("pin"), "numpy": md.version("numpy")},
        "sides": sides,
    }


def cmd_targets(args) -> None:
    doc = make_targets(args.shared)
    text = dump(doc) + "\n"
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(f"wrote {args.out} ({len(text)} bytes) sha256 {hashlib.sha256(text.encode()).hexdigest()}", file=sys.stderr)


# --------------------------------------------------------------------------- arms (pink)


def load_targets(path: Path, shared: Path) -> dict:
    doc = json.loads(path.read_text())
    assert doc["urdf"]["sha256"] == sha256(shared / doc["urdf"]["path"]), "URDF changed since targets were written"
    return doc


def arm_setup(shared: Path, side: str, gain: float):
    import pinocchio as pin
    import pink
    from pink.limits import ConfigurationLimit, VelocityLimit
    from pink.tasks import DampingTask, FrameTask, PostureTask

    model = build_arm(shared, side)
    data = model.createData()
    q0 = np.zeros(model.nq)
    assert np.all(model.lowerPositionLimit <= q0) and np.all(q0 <= model.upperPositionLimit)
    frame_task = FrameTask(
        EE[side], position_cost=POS_COST, orientation_cost=ORI_COST, lm_damping=LM_DAMPING, gain=gain
    )
    posture = PostureTask(cost=POSTURE_COST)
    posture.set_target(q0)
    tasks = [frame_task, posture, DampingTask(cost=DAMPING_COST)]
    limits = [ConfigurationLimit(model, config_limit_gain=CONFIG_LIMIT_GAIN), VelocityLimit(model)]
    conf = pink.Configuration(model, data, q0.copy())
    return model, data, conf, frame_task, tasks, limits, q0, pin


def arm_errors(pin, model, data, fid, q, tgt):
    pin.framesForwardKinematics(model, data, q)
    cur = data.oMf[fid]
    pe = float(np.linalg.norm(tgt.translation - cur.translation))
    oe = float(np.linalg.norm(pin.log3(cur.rotation.T @ tgt.rotation)))
    return pe, oe


def arm_part(args, mode: str) -> dict:
    import pinocchio as pin
    import pink
    import qpsolvers
    from pink import solve_ik

    doc = load_targets(args.targets, args.shared)
    gain = GAIN_EXACT if mode == "arms_exact" else GAIN_ONE_STEP
    setups = {}
    for side in SIDES:
        model, data, conf, frame_task, tasks, limits, q0, _ = arm_setup(args.shared, side, gain)
        fid = model.getFrameId(EE[side])
        s = doc["sides"][side]
        assert s["joint_names"] == arm_joints(side) and s["link"] == EE[side]
        tg = [pin.SE3(np.array(R, dtype=np.float64).reshape(3, 3), np.array(p, dtype=np.float64))
              for R, p in zip(s["rotation"], s["position"])]
        setups[side] = (model, data, conf, frame_task, tasks, limits, q0, fid, tg, np.array(s["q"]))
    solver = args.solver
    assert solver in qpsolvers.available_solvers, (solver, qpsolvers.available_solvers)
    qp_kwargs = {} if args.qp_eps is None else {"eps_abs": args.qp_eps, "eps_rel": 0.0}
    viol = [0.0]  # largest violation of the authors' clamp, in dq = v dt (rad)

    def step(conf, tasks, limits, model):
        q = conf.q
        v = solve_ik(conf, tasks, DT, solver=solver, limits=limits, **qp_kwargs)
        # The authors' clamp, v in [0.5 (lower - q)/dt, 0.5 (upper - q)/dt]: already a QP
        # constraint (ConfigurationLimit gain 0.5), which proxqp meets only to its tolerance, so it
        # is also applied by clipping, as the authors do; the largest pre-clip excess is recorded.
        v_lo = CONFIG_LIMIT_GAIN * (model.lowerPositionLimit - q) / DT
        v_hi = CONFIG_LIMIT_GAIN * (model.upperPositionLimit - q) / DT
        viol[0] = max(viol[0], float(np.max(v - v_hi)) * DT, float(np.max(v_lo - v)) * DT)
        conf.integrate_inplace(np.clip(v, v_lo, v_hi), DT)

    def one_pass():
        """Returns (elapsed_s, per-frame records) for both arms."""
        recs = {}
        elapsed = 0.0
        for side in SIDES:
            model, data, conf, frame_task, tasks, limits, q0, fid, tg, _ = setups[side]
            conf.update(q0.copy())
            out = []
            t0 = time.perf_counter()
            if mode == "arms_exact":
                for tgt in tg:
                    frame_task.set_target(tgt)
                    it = 0
                    while True:
                        pe, oe = arm_errors(pin, model, data, fid, conf.q, tgt)
                        if (pe < POS_TOL and oe < ORI_TOL) or it == MAX_ITERS:
                            break
                        step(conf, tasks, limits, model)
                        it += 1
                    out.append((it, pe, oe, conf.q.copy()))
            else:
                for tgt in tg:
                    frame_task.set_target(tgt)
                    step(conf, tasks, limits, model)
                    pe, oe = arm_errors(pin, model, data, fid, conf.q, tgt)
                    out.append((1, pe, oe, conf.q.copy()))
            elapsed += time.perf_counter() - t0
            recs[side] = out
        return elapsed, recs

    _, ref = one_pass()  # warm-up
    times = []
    pass_q_diff, pass_same_iters = 0.0, True
    for _ in range(args.repeats):
        el, recs = one_pass()
        times.append(el)
        for side in SIDES:  # every pass should do the same work (proxqp is not bit-reproducible)
            pass_same_iters &= [r[0] for r in recs[side]] == [r[0] for r in ref[side]]
            for a, b in zip(recs[side], ref[side]):
                pass_q_diff = max(pass_q_diff, float(np.max(np.abs(a[3] - b[3]))))
    n = sum(len(ref[s]) for s in SIDES)
    fps_all = [n / t for t in times]
    its = np.array([r[0] for s in SIDES for r in ref[s]])
    pe = np.array([r[1] for s in SIDES for r in ref[s]])
    oe = np.array([r[2] for s in SIDES for r in ref[s]])
    res = {
        "bench": "retarget",
        "impl": "pink",
        "what": mode,
        "frames": n,
        "frames_per_s": statistics.median(fps_all),
        "frames_per_s_all": fps_all,
        "repeats": args.repeats,
        "threads": 1,
        "passes_same_iterations": pass_same_iters,
        "passes_max_abs_q_diff_rad": pass_q_diff,
        "solver": solver,
        "qp_settings": qp_kwargs or "qpsolvers defaults",
        "max_clamp_violation_dq_rad": viol[0],
        "dt": DT,
        "gain": gain,
        "tasks": "FrameTask(pos 10, ori 1, lm_damping 1e-2) + PostureTask(1e-3, q=0) + DampingTask(0.1)",
        "limits": "ConfigurationLimit(gain 0.5) + VelocityLimit(URDF) in the QP, then v clipped to the 0.5 clamp",
        "start": "q = 0 at frame 0 of each arm, warm along the trajectory",
        "versions": {
            "python": platform.python_version(),
            **{k: md.version(k) for k in ("pin-pink", "pin", "qpsolvers", "proxsuite", "quadprog", "numpy")},
        },
    }
    if mode == "arms_exact":
        conv = (pe < POS_TOL) & (oe < ORI_TOL)
        qdiff = max(
            float(np.max(np.abs(np.array([r[3] for r in ref[s]]) - setups[s][9]))) for s in SIDES
        )
        res.update(
            {
                "tolerance": {"position_m": POS_TOL, "orientation_rad": ORI_TOL, "max_iterations": MAX_ITERS},
                "converged_fraction": float(conv.mean()),
                "converged_frames": int(conv.sum()),
                "median_iterations": float(np.median(its)),
                "mean_iterations": float(its.mean()),
                "max_iterations_used": int(its.max()),
                "iterations_frame0": [int(ref[s][0][0]) for s in SIDES],
                "steps_per_s": float(its.sum()) * statistics.median(fps_all) / n,
                "max_pos_err_m_converged": float(pe[conv].max()) if conv.any() else None,
                "max_ori_err_rad_converged": float(oe[conv].max()) if conv.any() else None,
                "max_pos_err_m_all": float(pe.max()),
                "max_ori_err_rad_all": float(oe.max()),
                "max_abs_q_minus_generating_rad": qdiff,
            }
        )
    else:
        steady = np.concatenate([np.array([r[1] for r in ref[s][ONE_STEP_SKIP:]]) for s in SIDES])
        res.update(
            {
                "mean_pos_err_mm": 1000.0 * float(pe.mean()),
                "mean_pos_err_mm_after_frame50": 1000.0 * float(steady.mean()),
                "p95_pos_err_mm": 1000.0 * float(np.percentile(pe, 95)),
                "max_pos_err_mm": 1000.0 * float(pe.max()),
                "mean_ori_err_rad": float(oe.mean()),
                "frame_rate_note": "targets are 50 Hz samples consumed one per 60 Hz controller tick",
            }
        )
    assert "torch" not in sys.modules, "pink part must stay PyTorch-free"
    res["peak_rss_mib"] = peak_rss_mib()
    return res


# --------------------------------------------------------------------------- hands (dex_retargeting)


def hands_part(args) -> dict:
    import logging
    import tempfile

    import torch

    torch.set_num_threads(1)
    logging.getLogger("dex_retargeting.yourdfpy").setLevel(logging.ERROR)
    spec = importlib.util.spec_from_file_location("hand_retarget_reference", HAND_SCRIPT)
    hrr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hrr)
    fixture = json.loads(HAND_FIXTURE.read_text())
    hrr.check_hat_yml(args.shared)

    scales = np.array(hrr.SCALES)[:, None]
    hands = {}
    with tempfile.TemporaryDirectory(prefix="bench-retarget-") as td:
        tempfile.tempdir = td  # RetargetingConfig.build() writes a URDF copy into mkdtemp()
        try:
            for side in SIDES:
                fx = fixture["hands"][side]
                assert fx["urdf"]["sha256"] == hrr.sha256(args.shared / hrr.URDF_HAND[side])
                rt = hrr.build_retargeting(args.shared, side)
                q_init = np.array(rt.last_qpos).copy()
                assert [float(v) for v in q_init] == fx["q_init"], side
                lms = [np.array(f["landmarks"], dtype=np.float64) for f in fx["frames"]]
                hands[side] = (rt, q_init, lms, [f["q_star"] for f in fx["frames"]])
        finally:
            tempfile.tempdir = None

    def one_pass():
        out = {}
        elapsed = 0.0
        for side in SIDES:
            rt, q_init, lms, _ = hands[side]
            opt = rt.optimizer
            rt.last_qpos = q_init.copy()
            thr = hrr.PROJECT_THRESHOLD[side]
            qs = []
            t0 = time.perf_counter()
            for lm in lms:
                vh = lm[hrr.HUMAN_TASK] - lm[hrr.HUMAN_ORIGIN]
                dist = np.linalg.norm(vh, axis=1)
                target = scales * vh
                weights = np.ones(7)
                for i in hrr.PROJECTED_VECTORS:
                    if dist[i] <= thr:
                        target[i] = hrr.PROJECT_TARGET
                        weights[i] = hrr.PROJECT_WEIGHT
                opt.huber_loss.weights = torch.from_numpy(weights)
                rt.retarget(target)
                qs.append(np.asarray(rt.last_qpos, dtype=np.float32).copy())
            elapsed += time.perf_counter() - t0
            out[side] = qs
        return elapsed, out

    _, ref = one_pass()  # warm-up, compared with the fixture
    diff = max(
        float(np.max(np.abs(np.array(ref[s], dtype=np.float64) - np.array(hands[s][3])))) for s in SIDES
    )
    times = []
    for _ in range(args.repeats):
        el, _o = one_pass()
        times.append(el)
    n = sum(len(hands[s][2]) for s in SIDES)
    fps_all = [n / t for t in times]
    return {
        "bench": "retarget",
        "impl": "dex_retargeting",
        "what": "hands",
        "frames": n,
        "frames_per_s": statistics.median(fps_all),
        "frames_per_s_all": fps_all,
        "repeats": args.repeats,
        "threads": 1,
        "max_abs_diff_vs_fixture_q_star": diff,
        "config": "scripts/hand_retarget_reference.py build_retargeting (nlopt LD_SLSQP, ftol_abs 1e-6)",
        "versions": {
            "python": platform.python_version(),
            **{k: md.version(k) for k in ("dex_retargeting", "torch", "nlopt", "pin", "numpy")},
        },
        "peak_rss_mib": peak_rss_mib(),
    }


# --------------------------------------------------------------------------- driver

PARTS = ("hands", "arms_exact", "arms_one_step")


def cmd_part(args) -> None:
    res = hands_part(args) if args.name == "hands" else arm_part(args, args.name)
    print(json.dumps(res, sort_keys=True), flush=True)


def cmd_bench(args) -> None:
    parts = [p for p in args.parts.split(",") if p]
    for p in parts:
        assert p in PARTS, p
    for p in parts:
        cmd = [
            sys.executable, str(Path(__file__).resolve()), "_part", p,
            "--shared", str(args.shared), "--targets", str(args.targets),
            "--repeats", str(args.repeats), "--solver", args.solver,
        ] + ([] if args.qp_eps is None else ["--qp-eps", repr(args.qp_eps)])
        r = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True)
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        assert len(lines) == 1, r.stdout
        print(lines[0], flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    shared_default = Path(os.environ.get("HP_SHARED", "/work/shared"))

    t = sub.add_parser("targets", help="write tests/data/retarget/arm_targets.json")
    t.add_argument("--shared", type=Path, default=shared_default)
    t.add_argument("--out", type=Path, default=TARGETS)
    t.set_defaults(fn=cmd_targets)

    for name, fn in (("bench", cmd_bench), ("_part", cmd_part)):
        b = sub.add_parser(name, help="run the measurements" if name == "bench" else argparse.SUPPRESS)
        if name == "_part":
            b.add_argument("name", choices=PARTS)
        else:
            b.add_argument("--parts", default=",".join(PARTS))
        b.add_argument("--shared", type=Path, default=shared_default)
        b.add_argument("--targets", type=Path, default=TARGETS)
        b.add_argument("--repeats", type=int, default=5)
        b.add_argument("--solver", default="proxqp")
        b.add_argument("--qp-eps", type=float, default=None,
                       help="pass eps_abs=QP_EPS, eps_rel=0 to the QP solver (default: its own defaults)")
        b.set_defaults(fn=fn)
    args = ap.parse_args()
    args.fn(args)


if __name__ == "__main__":
    main()
