//! `encode`: frozen DINOv2 features.
//!
//! As a pipeline stage (`describe` / `run --job`) it reads a canonical episode, decodes
//! each camera's JPEGs (honouring the channel order ingest recorded), runs the frozen
//! model in batches and writes one `hp.features/1` file (`features.safetensors`).
//! By hand:
//!
//! ```text
//! encode check-weights model.safetensors          # config derived from the file, or a precise error
//! encode bench --weights model.safetensors --batch 8 --runs 5 --height 224 --width 308
//! ```

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use hp_dinov2::dinov2::{Dinov2, Dinov2Config};

mod stage;

fn usage() -> ExitCode {
    eprintln!(
        "usage: encode check-weights FILE | encode bench --weights FILE [--batch N] [--runs N] [--height H] [--width W]"
    );
    ExitCode::from(2)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(cmd) = args.first() else {
        return usage();
    };
    if cmd == "describe" || cmd == "run" {
        return hp_core::stage::stage_main(stage::description(), stage::run);
    }
    let flag = |name: &str| {
        args.iter()
            .position(|a| a == name)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let num = |name: &str, d: usize| flag(name).and_then(|v| v.parse().ok()).unwrap_or(d);
    let device = Device::Cpu;
    match cmd.as_str() {
        "check-weights" => {
            let Some(path) = args.get(1) else {
                return usage();
            };
            match Dinov2::load(&PathBuf::from(path), &Dinov2Config::vit_small(), &device) {
                Ok(m) => {
                    println!("{path}: ok: {:?}", m.config);
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("encode: {e}");
                    ExitCode::from(1)
                }
            }
        }
        "bench" => {
            let Some(path) = flag("--weights") else {
                return usage();
            };
            let (b, runs, h, w) = (
                num("--batch", 8),
                num("--runs", 5),
                num("--height", 224),
                num("--width", 308),
            );
            let model =
                match Dinov2::load(&PathBuf::from(&path), &Dinov2Config::vit_small(), &device) {
                    Ok(m) => m,
                    Err(e) => {
                        eprintln!("encode: {e}");
                        return ExitCode::from(1);
                    }
                };
            let run = || -> Result<f64, Box<dyn std::error::Error>> {
                let x = Tensor::randn(0f32, 1.0, (b, 3, h, w), &device)?.to_dtype(DType::F32)?;
                model.forward(&x, &[2, 5, 8, 11])?; // warm-up
                let start = Instant::now();
                for _ in 0..runs {
                    model.forward(&x, &[2, 5, 8, 11])?;
                }
                Ok((b * runs) as f64 / start.elapsed().as_secs_f64())
            };
            match run() {
                Ok(ips) => {
                    println!(
                        "{{\"impl\":\"candle-cpu\",\"model\":\"{path}\",\"batch\":{b},\"runs\":{runs},\"height\":{h},\"width\":{w},\"images_per_s\":{ips:.3},\"threads\":{}}}",
                        std::thread::available_parallelism().map_or(1, |n| n.get())
                    );
                    ExitCode::SUCCESS
                }
                Err(e) => {
                    eprintln!("encode: {e}");
                    ExitCode::from(2)
                }
            }
        }
        _ => usage(),
    }
}
