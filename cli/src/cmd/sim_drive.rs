//! `freespace sim-drive`: writes a simulated drive ([`freespace_core::drive`]) through a
//! building as a ROS 2 MCAP log ([`freespace_logs::sim_drive`]): RGB (optional registered
//! depth), CameraInfo, the exact free-space masks, odometry and a 2-D laser, with the rules'
//! ground truth per frame (`--truth`).

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use freespace_core::drive::{DriveParams, TruthRule};
use freespace_core::scene::Appearance;
use freespace_logs::sim_drive::{write_sim_drive, DepthEncoding, SimDriveOptions};

/// Floors of the simulated building.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Floors {
    /// Glossy epoxy, terrazzo, diagonal checkers, studded rubber in saturated colours: unlike the
    /// generated scenes' (and most photos') floors.
    Unfamiliar,
    /// The generated scenes' tiles, wood, linoleum and carpet.
    Standard,
}

/// `freespace sim-drive`.
#[derive(Debug, Args)]
pub struct SimDriveArgs {
    /// Output MCAP (created or replaced).
    #[arg(long)]
    out: PathBuf,
    /// Seed of the building, its furniture and floors, the passes and the sensor noise; the
    /// same seed and flags give the same bytes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Length of the drive, minutes (at most 30).
    #[arg(long, default_value_t = 2.0)]
    minutes: f64,
    /// Also write registered depth on /camera/aligned_depth_to_color/image_raw (16uc1: mm, 0 =
    /// no reading; 32fc1: metres, NaN).
    #[arg(long, num_args = 0..=1, default_missing_value = "16uc1", value_enum)]
    depth: Option<DepthEncoding>,
    /// Leave out the exact free-space masks (/sim/free_mask, mono8, 255 = free).
    #[arg(long)]
    no_masks: bool,
    /// Image width, pixels.
    #[arg(long, default_value_t = 640)]
    width: usize,
    /// Image height, pixels.
    #[arg(long, default_value_t = 480)]
    height: usize,
    /// Camera rate, Hz (odometry 50 Hz, laser 20 Hz).
    #[arg(long, default_value_t = 5.0)]
    camera_hz: f64,
    /// Cruise speed, m/s (±10 % per pass).
    #[arg(long, default_value_t = 1.4)]
    cruise: f64,
    /// Floors of the building.
    #[arg(long, value_enum, default_value = "unfamiliar")]
    floors: Floors,
    /// No camera sensor noise (clean RGB, exact depth).
    #[arg(long)]
    no_noise: bool,
    /// Write every frame's ground truth here (JSON: stamp, pose, whether the paper's rules
    /// should pick it, the first broken condition, whether a rule on the samples must agree).
    #[arg(long)]
    truth: Option<PathBuf>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// Runs `freespace sim-drive`.
pub fn run(a: SimDriveArgs) -> Result<()> {
    let params = DriveParams {
        seed: a.seed,
        duration_s: a.minutes * 60.0,
        width: a.width,
        height: a.height,
        camera_hz: a.camera_hz,
        cruise_mps: a.cruise,
        appearance: match a.floors {
            Floors::Unfamiliar => Appearance::Unfamiliar,
            Floors::Standard => Appearance::Standard,
        },
        sensor_noise: !a.no_noise,
        ..DriveParams::default()
    };
    let opts = SimDriveOptions {
        depth: a.depth,
        masks: !a.no_masks,
    };
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let show = !a.quiet && std::io::stderr().is_terminal();
    let t0 = Instant::now();
    let mut bar = |done: usize, total: usize| {
        if show && (done.is_multiple_of(10) || done == total) {
            eprint!("\rframes {done}/{total}");
            let _ = std::io::stderr().flush();
        }
    };
    let (drive, report) = write_sim_drive(&params, &opts, &a.out, &mut bar)
        .with_context(|| format!("writing {}", a.out.display()))?;
    if show {
        eprintln!();
    }
    let secs = t0.elapsed().as_secs_f64();
    if let Some(path) = &a.truth {
        let frames: Vec<serde_json::Value> = (0..drive.frame_count())
            .filter_map(|i| drive.frame_info(i))
            .enumerate()
            .map(|(i, (stamp, pose, t))| {
                serde_json::json!({
                    "index": i,
                    "stamp_ns": stamp,
                    "x": pose.x, "y": pose.y, "yaw": pose.yaw,
                    "positive": t.positive,
                    "failed": t.failed.map(|r| match r {
                        TruthRule::Coverage => "coverage",
                        TruthRule::Speed => "speed",
                        TruthRule::Obstacle => "obstacle",
                    }),
                    "certain": t.certain,
                    "min_speed_mps": t.min_speed_mps,
                    "min_front_range_m": t.min_front_range_m,
                })
            })
            .collect();
        let doc = serde_json::json!({ "report": report, "frames": frames });
        std::fs::write(path, serde_json::to_vec_pretty(&doc)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let p = drive.params();
    println!(
        "{}: {:.1} min, {} frames {}x{} at {} Hz, {} odometry, {} scans, {} messages, {:.1} MB, in {secs:.1} s",
        a.out.display(),
        p.duration_s / 60.0,
        report.frames,
        p.width,
        p.height,
        p.camera_hz,
        report.odometry,
        report.scans,
        report.messages,
        report.bytes as f64 / 1e6
    );
    println!(
        "ground truth: {} of {} frames positive by the paper's rules ({} may go either way on the samples); failed: {:?}",
        report.truth_positives, report.frames, report.uncertain, report.truth_failed
    );
    println!(
        "positives: freespace positives {} --image-topic /camera/color/image_raw --wheel-topic /odom --laser-topic /scan --out DIR",
        a.out.display()
    );
    Ok(())
}
