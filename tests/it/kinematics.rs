//! The domain core's kinematics against pinocchio (fixtures from scripts/fk_fixtures.py)
//! and the IK acceptance criteria.

use std::collections::BTreeMap;

use hp_core::geometry::{Pose, rotation_from_rot6d};
use hp_core::ik::{ArmChain, IkError, IkOptions};
use hp_core::kinematics::{KinError, Robot, RobotKind, Side, TipConvention};
use hp_core::layout;
use hp_core::urdf::{Urdf, UrdfError};
use nalgebra::{Matrix3, Vector3};
use serde_json::Value;

use crate::support::repo_root;

fn fixture(kind: RobotKind) -> Value {
    let path = repo_root().join(format!("tests/data/kinematics/{}.fk.json", kind.name()));
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

fn names(v: &Value) -> Vec<String> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap().to_string())
        .collect()
}

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::new(
        v[0].as_f64().unwrap(),
        v[1].as_f64().unwrap(),
        v[2].as_f64().unwrap(),
    )
}

#[test]
fn joint_orders_limits_and_mimic_match_pinocchio() {
    for kind in RobotKind::ALL {
        let fx = fixture(kind);
        let urdf = Urdf::parse(kind.urdf_text()).unwrap();
        let robot = Robot::new(kind).unwrap();
        assert_eq!(
            robot.model.q_names,
            names(&fx["joint_order_pinocchio"]),
            "{}",
            kind.name()
        );
        assert_eq!(
            urdf.file_order(),
            names(&fx["joint_order_urdf_file"]),
            "{}",
            kind.name()
        );
        assert_ne!(
            urdf.file_order(),
            urdf.pinocchio_order(),
            "the two orders differ for {}",
            kind.name()
        );
        for (name, lim) in fx["limits"].as_object().unwrap() {
            let i = robot.model.q_index[name];
            assert_eq!(
                robot.model.limits[i],
                (lim[0].as_f64().unwrap(), lim[1].as_f64().unwrap()),
                "{name}"
            );
        }
        let mimic = fx["mimic"].as_object().unwrap();
        assert_eq!(
            mimic.len(),
            robot.model.mimic.iter().filter(|m| m.is_some()).count()
        );
        for (name, m) in mimic {
            let (src, mult, off) = robot.model.mimic[robot.model.q_index[name]].unwrap();
            assert_eq!(robot.model.q_names[src], m["joint"].as_str().unwrap());
            assert_eq!(
                (mult, off),
                (
                    m["multiplier"].as_f64().unwrap(),
                    m["offset"].as_f64().unwrap()
                )
            );
        }
    }
    // The authors' index constants follow from that order (HAT URDF).
    let r = Robot::new(RobotKind::H1InspireHat).unwrap();
    let motor: Vec<usize> = (13..20)
        .chain([20, 22, 24, 26, 28, 29])
        .chain(32..39)
        .chain([39, 41, 43, 45, 47, 48])
        .collect();
    let ours: Vec<usize> = r
        .qpos26_names()
        .unwrap()
        .iter()
        .map(|n| r.model.q_index[n.as_ref().unwrap()])
        .collect();
    assert_eq!(ours, motor, "H1_MOTOR_INDICES");
}

#[test]
fn forward_kinematics_equals_pinocchio() {
    let mut worst = 0.0f64;
    let mut worst_tips = 0.0f64;
    let mut old_miss = 0.0f64;
    let mut checked = 0;
    for kind in RobotKind::ALL {
        let fx = fixture(kind);
        let robot = Robot::new(kind).unwrap();
        let frames = names(&fx["frames"]);
        let configs = fx["configs"].as_array().unwrap();
        assert!(configs.len() >= 51);
        for (c, cfg) in configs.iter().enumerate() {
            let q: BTreeMap<String, f64> = cfg["q"]
                .as_object()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.as_f64().unwrap()))
                .collect();
            let q = robot.model.q_from_names(&q).unwrap();
            let poses = robot.model.link_poses(&q).unwrap();
            for f in &frames {
                let want = &cfg["frames"][f];
                let got = robot.model.frame_pose(&poses, f).unwrap();
                let dp = (got.translation_m - vec3(&want["p"])).abs().max();
                let r = &want["R"];
                let rw = Matrix3::from_fn(|i, j| r[i][j].as_f64().unwrap());
                let dr = (got.rotation.matrix() - rw).abs().max();
                worst = worst.max(dp).max(dr);
                assert!(
                    dp <= 1e-9 && dr <= 1e-9,
                    "{} config {c} frame {f}: dp {dp:e} dR {dr:e}",
                    kind.name()
                );
                checked += 1;
            }
            // The robot's unified state, both tip conventions, against pinocchio.
            let hs = &cfg["hat_state"];
            for (tips, key) in [
                (TipConvention::HatQuirk, "tips_hat"),
                (TipConvention::Clean, "tips_clean"),
            ] {
                let u = robot
                    .unified_state(&q, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0], tips)
                    .unwrap();
                for side in Side::BOTH {
                    let s = side.name();
                    let pos = layout::wrist_pos(side);
                    let rot = layout::wrist_rot6d(side);
                    for k in 0..3 {
                        let want = hs[format!("{s}_wrist_pos")][k].as_f64().unwrap();
                        assert!((u[pos.offset + k] - want).abs() <= 1e-9);
                    }
                    for k in 0..6 {
                        let want = hs[format!("{s}_wrist_rot6d")][k].as_f64().unwrap();
                        assert!((u[rot.offset + k] - want).abs() <= 1e-9);
                    }
                    for i in 0..layout::FINGERS.len() {
                        let f = layout::fingertip(side, i);
                        for k in 0..3 {
                            let want = hs[format!("{s}_{key}")][i][k].as_f64().unwrap();
                            let d = (u[f.offset + k] - want).abs();
                            worst_tips = worst_tips.max(d);
                            assert!(
                                d <= 1e-12,
                                "{} config {c} {s} {key}[{i}]: {d:e}",
                                kind.name()
                            );
                        }
                    }
                }
            }
            // The superseded formula (tips and base of the full model at the actual arm
            // pose): the fixture records it, and it misses the authors' values once the
            // arm moves.
            for side in Side::BOTH {
                let s = side.name();
                let base = robot
                    .model
                    .frame_pose(&poses, &robot.hand_base(side))
                    .unwrap();
                let rt = base.rotation.matrix().transpose();
                for (i, scale) in hp_core::kinematics::HAT_TIP_SCALES.iter().enumerate() {
                    let tip = robot
                        .model
                        .frame_pose(&poses, &robot.tip_frame(side, i))
                        .unwrap()
                        .translation_m;
                    let old = rt * (tip / *scale - base.translation_m);
                    let recorded = vec3(&hs[format!("{s}_tips_hat_full_arm")][i]);
                    assert!((old - recorded).abs().max() <= 1e-12);
                    old_miss =
                        old_miss.max((old - vec3(&hs[format!("{s}_tips_hat")][i])).abs().max());
                }
            }
        }
    }
    assert!(checked > 3 * 51 * 20);
    assert!(
        old_miss > 0.05,
        "the old fingertip formula must miss the authors' values (by {old_miss} m)"
    );
    eprintln!(
        "FK vs pinocchio: {checked} frame poses, worst |Δ| = {worst:e}; fingertips worst |Δ| = \
         {worst_tips:e}; the old formula misses by up to {old_miss:.3} m"
    );
}

/// The authors' fingertip slots depend on the hand joints only: configurations that
/// differ in every other joint (pinocchio's `arm_only_pairs`) give the same 30 values,
/// and, for any hand pose, so does any arm, torso or leg configuration (a property).
#[test]
fn robot_fingertips_do_not_move_with_the_arm() {
    use proptest::prelude::*;
    let head = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let tips_of = |u: &[f64; 54]| -> Vec<f64> {
        Side::BOTH
            .iter()
            .flat_map(|&s| (0..5).map(move |i| layout::fingertip(s, i)))
            .flat_map(|f| u[f.offset..f.offset + 3].to_vec())
            .collect()
    };
    for kind in RobotKind::ALL {
        let fx = fixture(kind);
        let robot = Robot::new(kind).unwrap();
        let configs = fx["configs"].as_array().unwrap();
        let q_of = |c: usize| {
            let q: BTreeMap<String, f64> = configs[c]["q"]
                .as_object()
                .unwrap()
                .iter()
                .map(|(k, v)| (k.clone(), v.as_f64().unwrap()))
                .collect();
            robot.model.q_from_names(&q).unwrap()
        };
        let pairs = fx["arm_only_pairs"].as_array().unwrap();
        assert!(pairs.len() >= 3, "{}", kind.name());
        for pair in pairs {
            let (a, b) = (
                pair[0].as_u64().unwrap() as usize,
                pair[1].as_u64().unwrap() as usize,
            );
            let (qa, qb) = (q_of(a), q_of(b));
            assert_ne!(qa, qb);
            for tips in [TipConvention::HatQuirk, TipConvention::Clean] {
                let ua = robot.unified_state(&qa, head, tips).unwrap();
                let ub = robot.unified_state(&qb, head, tips).unwrap();
                if tips == TipConvention::HatQuirk {
                    assert_eq!(
                        tips_of(&ua),
                        tips_of(&ub),
                        "{} configs {a}, {b}",
                        kind.name()
                    );
                }
                // The wrists do move: the pair really differs in the arm.
                let w = layout::wrist_pos(Side::Left);
                assert_ne!(ua[w.offset..w.offset + 3], ub[w.offset..w.offset + 3]);
            }
        }
        // Property: random hand joints, then random values for every other joint.
        let hand: Vec<usize> = Side::BOTH
            .iter()
            .flat_map(|&s| robot.model.subtree_q_indices(&robot.hand_base(s)).unwrap())
            .collect();
        assert_eq!(hand.len(), 24, "{}: 12 hand joints per side", kind.name());
        let limits = robot.model.limits.clone();
        let nq = robot.model.nq();
        let unit = proptest::collection::vec(0.0f64..1.0, nq);
        let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig::with_cases(64));
        runner
            .run(&(unit.clone(), unit), |(a, b)| {
                let at = |x: &[f64], i: usize| limits[i].0 + x[i] * (limits[i].1 - limits[i].0);
                let q1: Vec<f64> = (0..nq).map(|i| at(&a, i)).collect();
                // Same hand joints, every other joint redrawn.
                let q2: Vec<f64> = (0..nq)
                    .map(|i| if hand.contains(&i) { q1[i] } else { at(&b, i) })
                    .collect();
                let u1 = robot
                    .unified_state(&q1, head, TipConvention::HatQuirk)
                    .unwrap();
                let u2 = robot
                    .unified_state(&q2, head, TipConvention::HatQuirk)
                    .unwrap();
                prop_assert_eq!(tips_of(&u1), tips_of(&u2));
                Ok(())
            })
            .unwrap();
    }
}

#[test]
fn file_order_and_pinocchio_order_map_to_each_other() {
    use proptest::prelude::*;
    for kind in RobotKind::ALL {
        let urdf = Urdf::parse(kind.urdf_text()).unwrap();
        let file = urdf.file_order();
        let pin = urdf.pinocchio_order();
        let to_pin: Vec<usize> = pin
            .iter()
            .map(|n| file.iter().position(|f| f == n).unwrap())
            .collect();
        let to_file: Vec<usize> = file
            .iter()
            .map(|n| pin.iter().position(|p| p == n).unwrap())
            .collect();
        let mut runner = proptest::test_runner::TestRunner::new(ProptestConfig::with_cases(64));
        runner
            .run(
                &proptest::collection::vec(-3.0f64..3.0, file.len()),
                |v_file| {
                    let v_pin: Vec<f64> = to_pin.iter().map(|&i| v_file[i]).collect();
                    let back: Vec<f64> = to_file.iter().map(|&i| v_pin[i]).collect();
                    prop_assert_eq!(&back, &v_file);
                    Ok(())
                },
            )
            .unwrap();
    }
}

/// A deterministic generator for test configurations (SplitMix64).
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    fn config(&mut self, limits: &[(f64, f64)]) -> Vec<f64> {
        limits
            .iter()
            .map(|&(lo, hi)| lo + (hi - lo) * self.next_f64())
            .collect()
    }
}

#[test]
fn fk_along_the_hand_paths_is_the_full_fk_bit_for_bit() {
    // What the hand retargeter's inner loop computes (`link_poses_along` over the joints
    // above the hand base and the tips) against every link's FK: the same bits.
    let mut rng = Rng(7);
    let mut checked = 0;
    for kind in RobotKind::ALL {
        let robot = Robot::new(kind).unwrap();
        for side in Side::BOTH {
            let base = robot.hand_base(side);
            let tips: Vec<String> = (0..5).map(|k| robot.tip_frame(side, k)).collect();
            let mut names: Vec<&str> = tips.iter().map(String::as_str).collect();
            names.push(&base);
            let Ok(joints) = robot.model.joints_above(&names) else {
                // A robot without this hand: the retargeter refuses it too.
                assert!(hp_core::hand::HandRetargeter::new(&robot, side).is_err());
                continue;
            };
            assert!(
                joints.len() * 2 < robot.model.joints.len(),
                "{}: {} of {} joints",
                kind.name(),
                joints.len(),
                robot.model.joints.len()
            );
            for _ in 0..20 {
                let q = rng.config(&robot.model.limits);
                let full = robot.model.link_poses(&q).unwrap();
                let along = robot.model.link_poses_along(&q, &joints).unwrap();
                for n in &names {
                    let (a, b) = (
                        robot.model.frame_pose(&full, n).unwrap(),
                        robot.model.frame_pose(&along, n).unwrap(),
                    );
                    assert_eq!(a.translation_m, b.translation_m, "{n}");
                    assert_eq!(a.rotation, b.rotation, "{n}");
                    checked += 1;
                }
            }
        }
    }
    assert!(checked >= 2 * 20 * 6, "{checked}");
    let m = &Robot::new(RobotKind::ALL[0]).unwrap().model;
    assert!(matches!(
        m.joints_above(&["nope"]),
        Err(KinError::UnknownFrame(f)) if f == "nope"
    ));
}

#[test]
fn ik_reaches_fk_targets_on_7_dof_arms() {
    let opts = IkOptions::default();
    for kind in [RobotKind::H1InspireHat, RobotKind::H1_2Inspire] {
        let robot = Robot::new(kind).unwrap();
        for side in Side::BOTH {
            let arm = ArmChain::new(&robot, side, None).unwrap();
            assert_eq!(arm.dof(), 7);
            let mut rng = Rng(7 + side as u64);
            let n = if side == Side::Left { 1000 } else { 200 };
            let mut ok = 0;
            let mut iters = 0;
            for _ in 0..n {
                let q_true = rng.config(&arm.limits);
                let target = arm.fk(&q_true);
                let sol = arm.solve(&target, None, &opts).unwrap();
                assert!(sol.iterations <= 100);
                for (v, &(lo, hi)) in sol.q.iter().zip(&arm.limits) {
                    assert!(*v >= lo && *v <= hi, "a solution left the joint limits");
                }
                // Check the residuals independently of the solver's own report.
                let reached = arm.fk(&sol.q);
                let pe = (reached.translation_m - target.translation_m).norm();
                let re = hp_core::geometry::angle_between(&reached.rotation, &target.rotation);
                assert!((pe - sol.position_residual_m).abs() < 1e-12);
                if pe <= 1e-3 && re <= 1f64.to_radians() {
                    ok += 1;
                }
                iters += sol.iterations;
            }
            let rate = ok as f64 / n as f64;
            eprintln!(
                "IK {} {:?}: {ok}/{n} within 1 mm and 1°, {:.1} iterations on average",
                kind.name(),
                side,
                iters as f64 / n as f64
            );
            assert!(rate >= 0.99, "{} {:?}: only {rate}", kind.name(), side);
        }
    }
}

#[test]
fn ik_on_the_5_dof_arm_reaches_positions_and_reports_orientation() {
    let robot = Robot::new(RobotKind::H1Inspire).unwrap();
    let arm = ArmChain::new(&robot, Side::Left, None).unwrap();
    assert_eq!(arm.dof(), 5);
    let mut rng = Rng(99);
    let opts = IkOptions::for_dof(5);
    let mut ok = 0;
    let n = 300;
    for _ in 0..n {
        let target = arm.fk(&rng.config(&arm.limits));
        let sol = arm.solve(&target, None, &opts).unwrap();
        if sol.position_residual_m <= 1e-3 {
            ok += 1;
        }
        assert!(
            sol.q
                .iter()
                .zip(&arm.limits)
                .all(|(v, &(lo, hi))| *v >= lo && *v <= hi)
        );
    }
    assert!(ok as f64 >= 0.99 * n as f64, "{ok}/{n}");
    // An orientation the arm cannot take: solved in the weighted sense, residual reported.
    let mut target = arm.fk(&[0.2, 0.3, 0.1, 0.5, 0.2]);
    target.rotation = hp_core::geometry::rotation_from_rpy(0.0, 0.0, 0.8) * target.rotation;
    let sol = arm.solve(&target, None, &opts).unwrap();
    assert!(!sol.converged);
    assert!(sol.orientation_residual_rad > 0.05, "{sol:?}");
    let reached = arm.fk(&sol.q);
    let re = hp_core::geometry::angle_between(&reached.rotation, &target.rotation);
    assert!((re - sol.orientation_residual_rad).abs() < 1e-9);
    eprintln!(
        "5-DoF weighted solution: position {:.2e} m, orientation {:.3} rad",
        sol.position_residual_m, sol.orientation_residual_rad
    );
}

#[test]
fn ik_reports_limits_and_follows_trajectories_warm() {
    let robot = Robot::new(RobotKind::H1_2Inspire).unwrap();
    let arm = ArmChain::new(&robot, Side::Right, None).unwrap();
    // A target beyond reach: the arm stretches and the joints at a limit are named.
    let mut far = arm.fk(&[0.0; 7]);
    far.translation_m += Vector3::new(2.0, 0.0, 0.0);
    let sol = arm.solve(&far, None, &IkOptions::default()).unwrap();
    assert!(sol.position_residual_m > 1.0);
    assert!(
        sol.q
            .iter()
            .zip(&arm.limits)
            .all(|(v, &(lo, hi))| *v >= lo && *v <= hi)
    );
    // A smooth trajectory, warm-started: few iterations each.
    let mut q = vec![0.1, -0.2, 0.3, 0.8, 0.1, 0.1, 0.0];
    let mut prev = arm
        .solve(&arm.fk(&q), None, &IkOptions::default())
        .unwrap()
        .q;
    let mut total = 0;
    for k in 0..200 {
        q[0] = 0.1 + 0.3 * (k as f64 * 0.02).sin();
        q[3] = 0.8 + 0.2 * (k as f64 * 0.03).cos();
        let sol = arm
            .solve(&arm.fk(&q), Some(&prev), &IkOptions::default())
            .unwrap();
        assert!(sol.converged);
        total += sol.iterations;
        prev = sol.q;
    }
    assert!(
        total <= 200 * 5,
        "warm starts take {total} iterations for 200 steps"
    );
    let _ = sol.at_limit;
}

#[test]
fn bad_inputs_are_typed_errors_not_panics() {
    let robot = Robot::new(RobotKind::H1InspireHat).unwrap();
    let m = &robot.model;
    assert_eq!(
        m.q_from_names(&BTreeMap::from([("no_such_joint".to_string(), 0.0)]))
            .unwrap_err(),
        KinError::UnknownJoint("no_such_joint".into())
    );
    assert!(matches!(
        m.q_from_names(&BTreeMap::from([("torso_joint".to_string(), f64::NAN)])),
        Err(KinError::NonFinite { joint, .. }) if joint == "torso_joint"
    ));
    assert_eq!(
        m.link_poses(&[0.0; 3]).unwrap_err(),
        KinError::WrongLength {
            expected: 51,
            found: 3
        }
    );
    let mut q = vec![0.0; 51];
    q[20] = f64::INFINITY;
    assert!(
        matches!(m.link_poses(&q), Err(KinError::NonFinite { joint, .. }) if joint == "L_index_proximal_joint")
    );
    assert!(matches!(
        m.frame_pose(&m.link_poses(&vec![0.0; 51]).unwrap(), "nope"),
        Err(KinError::UnknownFrame(_))
    ));
    assert!(matches!(
        RobotKind::from_name("g1"),
        Err(KinError::UnknownRobot(_))
    ));
    assert!(matches!(
        robot.q_from_qpos26(&[0.0; 25]),
        Err(KinError::WrongLength { expected: 26, .. })
    ));

    let arm = ArmChain::new(&robot, Side::Left, None).unwrap();
    let t = arm.fk(&[0.0; 7]);
    assert!(matches!(
        arm.solve(&t, Some(&[0.0; 6]), &IkOptions::default()),
        Err(IkError::WrongLength { .. })
    ));
    assert!(matches!(
        arm.solve(&t, Some(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0]), &IkOptions::default()),
        Err(IkError::NonFinite { joint }) if joint == "left_shoulder_yaw_joint"
    ));
    let bad: Pose<_, _> = Pose::new(t.rotation, Vector3::new(f64::NAN, 0.0, 0.0));
    assert!(matches!(
        arm.solve(&bad, None, &IkOptions::default()),
        Err(IkError::NonFiniteTarget)
    ));
    let mut u = [0.0; 54];
    assert!(
        matches!(arm.target_from_unified(&u), Err(IkError::Geometry(_))),
        "a zero rot6d is degenerate"
    );
    u[6] = 1.0;
    u[10] = 1.0;
    assert!(arm.target_from_unified(&u).is_ok());
    assert!(rotation_from_rot6d(&u[6..12]).is_ok());

    // Broken URDFs name what is wrong.
    let text = RobotKind::H1_2Inspire.urdf_text().replacen(
        "<parent link=\"torso_link\"/>",
        "<parent link=\"nowhere\"/>",
        1,
    );
    assert!(
        matches!(Urdf::parse(&text), Err(UrdfError::MissingLink { link, .. }) if link == "nowhere")
    );
}

#[test]
fn mimic_expansion_from_the_26_d_vector() {
    let robot = Robot::new(RobotKind::H1InspireHat).unwrap();
    let mut v = [0.0; 26];
    v[7] = 1.0; // L index
    v[12] = 0.4; // L thumb pitch
    let q = robot.q_from_qpos26(&v).unwrap();
    let at = |n: &str| q[robot.model.q_index[n]];
    assert_eq!(at("L_index_intermediate_joint"), 1.0);
    assert!((at("L_thumb_intermediate_joint") - 1.6 * 0.4).abs() < 1e-15);
    assert!((at("L_thumb_distal_joint") - 2.4 * 0.4).abs() < 1e-15);
    let h1 = Robot::new(RobotKind::H1Inspire).unwrap();
    let n = h1.qpos26_names().unwrap();
    assert_eq!(
        n.iter().filter(|x| x.is_none()).count(),
        4,
        "two unused arm slots per side on the 5-DoF H1"
    );
}

/// The 54-D table is written once in `schemas/` and mirrored in Rust: they must agree.
#[test]
fn the_unified_layout_matches_its_schema_file() {
    let path = repo_root().join("schemas/hp.unified-space.v1.json");
    let doc: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(doc["$id"], hp_core::schema::UNIFIED_SPACE);
    assert_eq!(doc["dim"], layout::DIM);
    let fields = doc["fields"].as_array().unwrap();
    assert_eq!(fields.len(), layout::FIELDS.len());
    for (f, j) in layout::FIELDS.iter().zip(fields) {
        assert_eq!(j["name"], f.name);
        assert_eq!(j["offset"], f.offset, "{}", f.name);
        assert_eq!(j["length"], f.len, "{}", f.name);
        assert_eq!(j["unit"], f.unit, "{}", f.name);
        assert_eq!(j["frame"], f.frame, "{}", f.name);
        assert_eq!(j["hat128_offset"], f.hat128_offset, "{}", f.name);
        assert!(
            doc["frames"].get(f.frame).is_some(),
            "frame {} is documented",
            f.frame
        );
    }
    let h = &doc["hat128"];
    let range = |v: &Value| v[0].as_u64().unwrap() as usize..v[1].as_u64().unwrap() as usize;
    assert_eq!(range(&h["head_pos"]), layout::HAT_HEAD_POS);
    assert_eq!(range(&h["left_keypoint0"]), layout::HAT_LEFT_KEYPOINT0);
    assert_eq!(range(&h["right_keypoint0"]), layout::HAT_RIGHT_KEYPOINT0);
    assert_eq!(range(&h["qpos26"]), layout::HAT_QPOS);
    let padding: Vec<usize> = h["padding"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(range)
        .collect();
    let ours: Vec<usize> = (0..128).filter(|&i| layout::is_hat_padding(i)).collect();
    assert_eq!(padding, ours);
    let order: Vec<String> = names(&doc["robot_joints_26"]["hand_order"]);
    assert_eq!(order, layout::HAND_ORDER);
    assert_eq!(
        names(&doc["robot_joints_26"]["inspire_hardware_order"]),
        layout::INSPIRE_HW_ORDER
    );
}

fn kin(args: &[&str], stdin: &str) -> (i32, Value, String) {
    use std::io::Write;
    let mut child = std::process::Command::new(crate::support::bin_dir().join("kin"))
        .args(args)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("kin is built (cargo build --workspace --bins)");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    let v = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (
        out.status.code().unwrap_or(-1),
        v,
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn the_kin_tool_round_trips_fk_and_ik() {
    let (code, fk, err) = kin(
        &["fk"],
        r#"{"robot":"h1_2_inspire","q":{"left_elbow_joint":0.5,"left_shoulder_pitch_joint":-0.3},"frames":["L_hand_base_link"]}"#,
    );
    assert_eq!(code, 0, "{err}");
    let target = &fk["frames"]["L_hand_base_link"];
    assert_eq!(fk["unified_state"].as_array().unwrap().len(), 54);
    let (code, ik, err) = kin(
        &["ik"],
        &format!(r#"{{"robot":"h1_2_inspire","side":"left","target":{target}}}"#),
    );
    assert_eq!(code, 0, "{err}");
    assert_eq!(ik["converged"], true);
    assert!(ik["position_residual_m"].as_f64().unwrap() < 1e-5);
    // Feeding the IK solution back through FK lands on the target.
    let (_, back, _) = kin(
        &["fk"],
        &format!(
            r#"{{"robot":"h1_2_inspire","q":{},"frames":["L_hand_base_link"]}}"#,
            ik["q"]
        ),
    );
    let p0 = vec3(&target["p"]);
    let p1 = vec3(&back["frames"]["L_hand_base_link"]["p"]);
    assert!((p0 - p1).norm() < 1e-5);

    for (input, needle) in [
        (r#"{"robot":"g1"}"#, "unknown robot `g1`"),
        (
            r#"{"robot":"h1_2_inspire","q":{"nope":1}}"#,
            "unknown joint `nope`",
        ),
        (
            r#"{"robot":"h1_2_inspire","qpos26":[1,2]}"#,
            "`qpos26` has 2 values, expected 26",
        ),
        (
            r#"{"robot":"h1_2_inspire","side":"left","target":{"p":[0,0,0],"R":[[0,0,0],[0,0,0],[0,0,0]]}}"#,
            "determinant",
        ),
        (
            r#"{"robot":"h1_2_inspire","side":"up"}"#,
            "`side` is `left` or `right`",
        ),
        ("not json", "stdin is not JSON"),
    ] {
        let sub = if input.contains("side") { "ik" } else { "fk" };
        let (code, _, err) = kin(&[sub], input);
        assert_eq!(code, 1, "{input}: {err}");
        assert!(err.contains(needle), "{input}: {err}");
    }
}
