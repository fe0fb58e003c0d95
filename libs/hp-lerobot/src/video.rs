//! One camera of one episode → an mp4 at a constant frame rate, by the `ffmpeg` binary
//! (Debian's `ffmpeg` package; `ingest-human` already needs it on every machine that
//! runs the pipeline). The stored JPEGs are piped in as they are (`image2pipe`, ffmpeg's
//! own MJPEG decoder), so frame k has pts k / fps exactly, as lerobot's decoders check
//! (±1e-4 s).
//!
//! Deterministic: one encoder thread (x264's output depends on its thread count, which
//! would otherwise follow the machine's cores), bit-exact muxing, no metadata; episodes'
//! cameras are encoded by concurrent processes instead.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use hp_core::StageError;

/// How the videos are encoded (the stages' `vcodec`, `crf`, `x264_preset` and `gop`
/// parameters).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Codec {
    /// `h264` (libx264, the default) or `libsvtav1` (lerobot's default).
    pub name: String,
    pub crf: i64,
    /// x264's speed/size trade-off (`medium`, x264's and lerobot's default; tests use
    /// `ultrafast`).
    pub x264_preset: String,
    /// Keyframe interval (lerobot: 2, so a random frame decodes after at most one other).
    pub gop: i64,
}

impl Codec {
    pub fn check(&self) -> Result<(), StageError> {
        const PRESETS: [&str; 10] = [
            "ultrafast",
            "superfast",
            "veryfast",
            "faster",
            "fast",
            "medium",
            "slow",
            "slower",
            "veryslow",
            "placebo",
        ];
        if !PRESETS.contains(&self.x264_preset.as_str()) {
            return Err(StageError::internal(format!(
                "x264_preset `{}`: one of {PRESETS:?}",
                self.x264_preset
            )));
        }
        match self.name.as_str() {
            "h264" | "libsvtav1" => Ok(()),
            other => Err(StageError::internal(format!(
                "vcodec `{other}`: use h264 or libsvtav1"
            ))),
        }
    }

    /// The codec's name as lerobot records it (`video.codec`: PyAV's canonical name).
    pub fn canonical(&self) -> &'static str {
        if self.name == "libsvtav1" {
            "av1"
        } else {
            "h264"
        }
    }

    fn args(&self) -> Vec<String> {
        let mut a: Vec<String> = match self.name.as_str() {
            "libsvtav1" => vec![
                "-c:v".into(),
                "libsvtav1".into(),
                "-preset".into(),
                "12".into(),
                "-svtav1-params".into(),
                "lp=1".into(),
            ],
            _ => vec![
                "-c:v".into(),
                "libx264".into(),
                "-preset".into(),
                self.x264_preset.clone(),
                "-threads".into(),
                "1".into(),
            ],
        };
        a.extend([
            "-crf".into(),
            self.crf.to_string(),
            "-g".into(),
            self.gop.to_string(),
            "-pix_fmt".into(),
            "yuv420p".into(),
        ]);
        a
    }
}

/// What a camera's frames need on the way: R and B swapped (episodes stored `bgr`),
/// scaled to the dataset's size.
pub struct Filters {
    pub swap_rb: bool,
    pub scale_to: Option<(u32, u32)>,
}

/// An ffmpeg process encoding one mp4.
pub struct Encoder {
    child: Child,
    stdin: Option<ChildStdin>,
    out: PathBuf,
    log: PathBuf,
    pub frames: u64,
}

impl Encoder {
    pub fn spawn(out: &Path, fps: i64, codec: &Codec, f: &Filters) -> Result<Encoder, StageError> {
        if let Some(parent) = out.parent() {
            std::fs::create_dir_all(parent).map_err(|e| StageError::io(parent, e))?;
        }
        let log = out.with_extension("ffmpeg.log");
        let log_file = std::fs::File::create(&log).map_err(|e| StageError::io(&log, e))?;
        let mut vf = Vec::new();
        if f.swap_rb {
            vf.push("colorchannelmixer=rr=0:rb=1:bb=0:br=1".to_string());
        }
        if let Some((w, h)) = f.scale_to {
            vf.push(format!("scale={w}:{h}:flags=bicubic"));
        }
        let mut cmd = Command::new("ffmpeg");
        cmd.args(["-nostats", "-y", "-v", "error", "-threads", "1"])
            .args(["-f", "image2pipe", "-c:v", "mjpeg", "-framerate"])
            .arg(fps.to_string())
            .args(["-i", "-"]);
        if !vf.is_empty() {
            cmd.arg("-vf").arg(vf.join(","));
        }
        cmd.args(codec.args())
            .args(["-an", "-fflags", "+bitexact", "-flags:v", "+bitexact"])
            .args([
                "-map_metadata",
                "-1",
                "-movflags",
                "+faststart",
                "-f",
                "mp4",
            ])
            .arg(out)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::from(log_file));
        let mut child = cmd.spawn().map_err(|e| {
            StageError::internal(format!(
                "cannot run ffmpeg (Debian: apt-get install ffmpeg): {e}"
            ))
        })?;
        let stdin = child.stdin.take();
        Ok(Encoder {
            child,
            stdin,
            out: out.to_path_buf(),
            log,
            frames: 0,
        })
    }

    /// Feed one frame's JPEG.
    pub fn push(&mut self, jpeg: &[u8]) -> Result<(), StageError> {
        self.frames += 1;
        match self.stdin.as_mut() {
            Some(s) => s.write_all(jpeg).map_err(|e| self.failed(&e.to_string())),
            None => Err(self.failed("stdin closed")),
        }
    }

    fn failed(&mut self, what: &str) -> StageError {
        drop(self.stdin.take());
        let _ = self.child.wait();
        let log = std::fs::read_to_string(&self.log).unwrap_or_default();
        StageError::internal(format!(
            "ffmpeg encoding {}: {what}: {}",
            self.out.display(),
            log.trim()
        ))
    }

    /// Close the input and wait for the file.
    pub fn finish(mut self) -> Result<u64, StageError> {
        drop(self.stdin.take());
        let status = self
            .child
            .wait()
            .map_err(|e| StageError::internal(format!("waiting for ffmpeg: {e}")))?;
        if !status.success() {
            return Err(self.failed(&format!("exit {status}")));
        }
        let _ = std::fs::remove_file(&self.log);
        Ok(self.frames)
    }
}

/// `ffmpeg -version`'s first line (provenance in `hp-export.json`).
pub fn ffmpeg_version() -> String {
    Command::new("ffmpeg")
        .arg("-version")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| {
            s.lines()
                .next()
                .map(|l| l.split(" Copyright").next().unwrap_or(l).to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}
