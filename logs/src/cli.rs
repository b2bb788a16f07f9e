//! The `freespace positives` command line (feature `cli`): shared by the `freespace` binary
//! and the stand-alone `freespace-positives`.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;

use crate::{
    describe_topics, extract_positives, list_topics, parse_sector, scan, suggest_topics, NullSink,
    PositivesConfig, Progress,
};

/// Pick the traversable training frames out of robot logs (ROS 1 .bag, ROS 2
/// .mcap) with the paper's rules. Without topic flags, lists the topics and
/// suggests which to use.
#[derive(clap::Parser, Debug)]
#[command(name = "freespace-positives", version)]
pub struct PositivesArgs {
    /// Logs: ROS 1 .bag (v2.0), .mcap, or rosbag2 folders with .mcap files.
    #[arg(required = true)]
    logs: Vec<PathBuf>,
    /// Output folder (positives/*.png, manifest.csv/json, summary.json/txt).
    #[arg(long)]
    out: Option<PathBuf>,
    /// The topics and the rules.
    #[command(flatten)]
    rules: RuleArgs,
    /// Use the suggested topic for every role not given.
    #[arg(long)]
    auto: bool,
    /// Label only: write the manifests, no images.
    #[arg(long)]
    dry_run: bool,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
}

/// The positives rules' options (topics, thresholds, windows), shared by `freespace positives`
/// and `freespace adapt`.
#[derive(clap::Args, Debug, Clone)]
pub struct RuleArgs {
    /// Camera topic (sensor_msgs/Image or CompressedImage).
    #[arg(long)]
    pub image_topic: Option<String>,
    /// Wheel topic (sensor_msgs/JointState or nav_msgs/Odometry).
    #[arg(long)]
    pub wheel_topic: Option<String>,
    /// Laser topic (sensor_msgs/LaserScan).
    #[arg(long)]
    pub laser_topic: Option<String>,
    /// Minimum wheel speed, m/s.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Window centred on each frame, s.
    #[arg(long, default_value_t = 2.5)]
    pub window: f64,
    /// Minimum frontal laser range, m.
    #[arg(long, default_value_t = 1.2)]
    pub min_range: f64,
    /// Frontal sector FROM:TO in degrees (0 = ahead, counter-clockwise positive).
    #[arg(long, default_value = "-30:30", allow_hyphen_values = true)]
    pub sector: String,
    /// Wheel radius, m (needed for JointState: rad/s -> m/s).
    #[arg(long)]
    pub wheel_radius: Option<f64>,
    /// Comma-separated wheel joint names (default: every joint with a velocity).
    #[arg(long, value_delimiter = ',')]
    pub wheel_joints: Vec<String>,
    /// Track width for Odometry wheel topics, m: derives left/right wheel speeds.
    #[arg(long)]
    pub track_width: Option<f64>,
    /// Time-alignment tolerance between topics, s.
    #[arg(long, default_value_t = 0.1)]
    pub tolerance: f64,
    /// Obstacle rule: `window` = no laser reading within --min-range in any scan of the window
    /// (the paper's statement; scans must cover the window), `frame` = in the scan at the
    /// frame's time only.
    #[arg(long, value_enum, default_value = "window")]
    pub laser_window: crate::LaserWindow,
}

impl RuleArgs {
    /// The rules' configuration (the sector parsed and checked).
    pub fn config(&self) -> Result<PositivesConfig, crate::LogError> {
        Ok(PositivesConfig {
            image_topic: self.image_topic.clone(),
            wheel_topic: self.wheel_topic.clone(),
            laser_topic: self.laser_topic.clone(),
            speed: self.speed,
            window: self.window,
            min_range: self.min_range,
            sector_deg: parse_sector(&self.sector)?,
            wheel_radius: self.wheel_radius,
            wheel_joints: self.wheel_joints.clone(),
            track_width: self.track_width,
            tolerance: self.tolerance,
            laser_window: self.laser_window,
            ..PositivesConfig::default()
        })
    }
}

/// Runs the command: exit code 0 = all logs read, 1 = a log was broken (outputs kept).
pub fn run(args: PositivesArgs) -> Result<ExitCode, crate::LogError> {
    let no_topics = args.rules.image_topic.is_none()
        && args.rules.wheel_topic.is_none()
        && args.rules.laser_topic.is_none()
        && !args.auto;
    if no_topics || args.out.is_none() && !args.dry_run {
        list(&args.logs)?;
        if !no_topics {
            eprintln!("error: --out DIR is required to extract (or --dry-run)");
            return Ok(ExitCode::from(2));
        }
        return Ok(ExitCode::SUCCESS);
    }
    let cfg = args.rules.config()?;
    let show = !args.quiet && std::io::stderr().is_terminal();
    let mut last_pct = u64::MAX;
    let mut bar = |p: &Progress<'_>| {
        if !show {
            return;
        }
        let pct = (p.bytes_done * 100)
            .checked_div(p.bytes_total)
            .unwrap_or(100);
        if pct == last_pct {
            return;
        }
        last_pct = pct;
        let filled = (pct / 4) as usize;
        eprint!(
            "\r[{}/{}] {} [{}{}] {:3}%  {} frames, {} positive",
            p.file_index + 1,
            p.file_count,
            p.path
                .file_name()
                .map(|s| s.to_string_lossy())
                .unwrap_or_default(),
            "#".repeat(filled),
            " ".repeat(25 - filled.min(25)),
            pct,
            p.frames,
            p.positives
        );
        let _ = std::io::stderr().flush();
    };
    let report = match (&args.out, args.dry_run) {
        (Some(out), false) => extract_positives(&args.logs, &cfg, out, &mut bar)?,
        (out, _) => {
            let r = scan(&args.logs, &cfg, &mut NullSink, &mut bar)?;
            if let Some(out) = out {
                crate::write_manifest(&r, out)?;
            }
            r
        }
    };
    if show {
        eprintln!();
    }
    print!("{}", crate::summary_text(&report));
    if let Some(e) = report.first_error() {
        eprintln!("error: {e}");
        return Ok(ExitCode::from(1));
    }
    Ok(ExitCode::SUCCESS)
}

fn list(logs: &[PathBuf]) -> Result<(), crate::LogError> {
    for path in crate::source::expand_paths(logs)? {
        let l = list_topics(&path)?;
        println!("{} ({:?}):", path.display(), l.format);
        for t in &l.topics {
            let n = t.count.map(|n| n.to_string()).unwrap_or("?".into());
            println!("  {:<45} {:<32} {:>8} msgs", t.topic, t.msg_type, n);
        }
        if let Some(e) = &l.error {
            println!("  (listing stopped early: {e})");
        }
        let s = suggest_topics(&l.topics);
        let first = |v: &[String]| v.first().cloned();
        println!("suggested:");
        println!(
            "  --image-topic {}",
            first(&s.image).unwrap_or("<none of Image/CompressedImage>".into())
        );
        println!(
            "  --wheel-topic {}",
            first(&s.wheel).unwrap_or("<none of JointState/Odometry>".into())
        );
        println!(
            "  --laser-topic {}",
            first(&s.laser).unwrap_or("<none of LaserScan>".into())
        );
        if s.image.is_empty() || s.wheel.is_empty() || s.laser.is_empty() {
            println!("  topics present: {}", describe_topics(&l.topics));
        }
    }
    Ok(())
}
