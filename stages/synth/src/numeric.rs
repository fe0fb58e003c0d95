//! The benchmark mode: PH2D-sized numeric episodes (128-D action and state as PH2D
//! processed HDF5), no rendering and no IK.

use std::path::Path;

use anyhow::Result;
use hp_core::kinematics::{H1_HEAD_POS_M, Side};
use hp_core::layout;
use nalgebra::{Rotation3, Vector3};

use crate::config::{Config, draw_scene};
use hp_world::kit::{FPS, Kit, human_unified, tips_in_base};
use hp_world::world::{self, Rng};

/// One benchmark episode: PH2D processed HDF5, numbers only (human: the unified vector of
/// the trajectory at 30 Hz, state = previous action with the head zeroed; robot: the
/// targets as both, as FK of an exact IK would give them).
pub(crate) fn numeric_episode(k: &Kit, cfg: &Config, i: usize, out: &Path) -> Result<()> {
    let human = i >= cfg.robot.episodes;
    let idx = if human { i - cfg.robot.episodes } else { i };
    let mut rng = Rng::derive(cfg.seed, if human { 1 } else { 2 }, idx as u64);
    let dist = if human { &cfg.human } else { &cfg.robot };
    let sc = draw_scene(dist, &mut rng);
    let look = world::look(&sc.object);
    let obj0 = k.table.cell_center(sc.placement);
    let speed = if human {
        1.0 / rng.range(cfg.human_speedup.0, cfg.human_speedup.1)
    } else {
        1.0
    };
    let traj = k.plan(&sc.task, obj0, look.height_m, speed, &mut rng);
    let n = (traj.duration_s * FPS).ceil() as usize + 1;
    let tips_open = [
        tips_in_base(k, Side::Left, 0.0)?,
        tips_in_base(k, Side::Right, 0.0)?,
    ];
    let tips_closed = [
        tips_in_base(k, Side::Left, 1.0)?,
        tips_in_base(k, Side::Right, 1.0)?,
    ];
    let head = Vector3::from(H1_HEAD_POS_M);
    let mut action = Vec::with_capacity(n * 128);
    let mut units = Vec::with_capacity(n);
    for f in 0..n {
        let hands = traj.hands(f as f64 / FPS);
        let tips: [[Vector3<f64>; 5]; 2] = std::array::from_fn(|s| {
            std::array::from_fn(|t| {
                tips_open[s][t] * (1.0 - hands[s].closure) + tips_closed[s][t] * hands[s].closure
            })
        });
        let wrists = [
            (hands[0].rot, hands[0].pos_m - head),
            (hands[1].rot, hands[1].pos_m - head),
        ];
        units.push(human_unified(&Rotation3::identity(), &wrists, &tips));
    }
    let hat = |u: &[f64; 54]| -> Result<[f32; 128]> {
        let v = layout::to_hat128(u, &layout::HatExtras::default())?;
        Ok(v.map(|x| x as f32))
    };
    let mut state = Vec::with_capacity(n * 128);
    for f in 0..n {
        action.extend(hat(&units[f])?);
        let mut s = if human {
            units[f.saturating_sub(1)]
        } else {
            units[f]
        };
        if human {
            s[0..6].fill(0.0);
        }
        state.extend(hat(&s)?);
    }
    let folder = if human {
        format!("1{:03}-{}_synth_human", sc.placement, sc.task)
    } else {
        format!("3{:03}-{}_synth_robot", sc.placement, sc.task)
    };
    let dir = out.join("ph2d").join(folder);
    std::fs::create_dir_all(&dir)?;
    let f = hdf5_metno::File::create(dir.join(format!("processed_episode_{i}.hdf5")))?;
    f.new_dataset::<f32>()
        .shape([n, 128])
        .create("action")?
        .write_raw(&action)?;
    f.new_dataset::<f32>()
        .shape([n, 128])
        .create("observation.state")?
        .write_raw(&state)?;
    let vs = |v: &str| -> Result<hdf5_metno::types::VarLenUnicode> { Ok(v.parse()?) };
    f.new_attr::<hdf5_metno::types::VarLenUnicode>()
        .create("description")?
        .write_scalar(&vs(&sc.description)?)?;
    let emb = if human {
        "human_synth"
    } else {
        "h1_2_inspire_synth"
    };
    f.new_attr::<hdf5_metno::types::VarLenUnicode>()
        .create("embodiment")?
        .write_scalar(&vs(emb)?)?;
    f.new_attr::<bool>().create("sim")?.write_scalar(&true)?;
    Ok(())
}
