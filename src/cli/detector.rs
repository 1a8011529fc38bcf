//! `gmmdet synthetic-detector`: a detector process publishing synthetic frames.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;

use gmmdet_core::model::Head;
use gmmdet_ipc::{monotonic_ns, DetectorPublisher};
use gmmdet_toolkit::synthetic::{FrameArrays, World};

use super::say;
use super::serve::QosArgs;
use super::value::{count, finite_in};
use gmmdet_ipc::schema::MAX_DETECTIONS;

#[derive(clap::Args)]
pub struct Args {
    /// Service name (NAME/logits).
    #[arg(long, default_value = "gmmdet")]
    pub service: String,
    /// Known classes of the synthetic world (logit dimension = classes + 1, softmax head), 2 to 1000.
    #[arg(long, default_value_t = 15, value_parser = count(2, 1000))]
    pub classes: usize,
    /// Detections per frame (1 to 65536).
    #[arg(long, default_value_t = 20, value_parser = count(1, MAX_DETECTIONS as u64))]
    pub detections: usize,
    /// Frames to publish (0: until Ctrl-C).
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
    /// First frame id (a restarted detector may continue its ids, so no frame goes uncounted).
    #[arg(long, default_value_t = 0)]
    pub first_frame: u64,
    /// Frames per second, 0.01 to 1000000.
    #[arg(long, default_value_t = 100.0, value_parser = finite_in(0.01, 1e6))]
    pub rate: f64,
    /// Detector id written into every batch.
    #[arg(long, default_value_t = 1)]
    pub detector_id: u64,
    /// Seed of the synthetic world.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Before publishing each frame, write its id into FILE (20 decimal digits and a newline, at
    /// offset 0): a detector killed with SIGKILL cannot say what it published, but FILE then
    /// holds the last id it attempted, A, and a successor started with --first-frame A+1
    /// leaves no frame uncounted (one attempted but not sent is a gap every subscriber counts).
    #[arg(long, value_name = "FILE")]
    pub progress: Option<PathBuf>,
    #[command(flatten)]
    pub qos: QosArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    let progress = a.progress.as_deref().map(Progress::create).transpose()?;
    let mut world = World::new(a.classes, a.seed);
    let d = world.dim();
    let det = DetectorPublisher::new(
        &a.service,
        a.detector_id,
        Head::Softmax,
        d as u32,
        a.qos.qos(),
    )?;
    let period = Duration::from_secs_f64(1.0 / a.rate);
    let mut next = Instant::now();
    let mut frame_id = a.first_frame;
    let mut published = 0u64;
    say(&format!(
        "ready: publishing on {}/logits, D = {d}",
        a.service
    ));
    while a.frames == 0 || published < a.frames {
        let f = FrameArrays::new(&world.frame(a.detections));
        if let Some(p) = &progress {
            p.record(frame_id)?;
        }
        det.publish(&f.frame(frame_id, monotonic_ns()))?;
        frame_id = frame_id.wrapping_add(1);
        published += 1;
        next += period;
        if !det.wait(next.saturating_duration_since(Instant::now())) {
            break;
        }
    }
    say(&format!("published {published} frames"));
    Ok(())
}

/// The `--progress` file: opened once, then one fixed-width write at offset 0 per frame.
struct Progress {
    file: File,
    path: PathBuf,
}

impl Progress {
    fn create(path: &Path) -> anyhow::Result<Self> {
        let file = File::create(path)
            .with_context(|| format!("--progress: creating {}", path.display()))?;
        Ok(Self {
            file,
            path: path.to_path_buf(),
        })
    }

    /// Writes `frame_id`; fixed width, so a shorter id never leaves digits of a longer one.
    fn record(&self, frame_id: u64) -> anyhow::Result<()> {
        let mut text = [b'0'; 21];
        text[20] = b'\n';
        let mut v = frame_id;
        for digit in text[..20].iter_mut().rev() {
            *digit = b'0' + (v % 10) as u8;
            v /= 10;
        }
        self.file
            .write_all_at(&text, 0)
            .with_context(|| format!("--progress: writing {}", self.path.display()))
    }
}
