//! `freespace` command-line entry point: the command tree and dispatch. Each command's
//! arguments and its call into the libraries live in [`cmd`].

mod cmd;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use cmd::{adapt, annotate, eval, fleet, label, merge, models, onnx, positives, predict, self_train, serve, sim_drive, train};

#[derive(Parser)]
#[command(
    name = "freespace",
    version,
    about = "Free-space segmentation of indoor photos"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Label photos automatically (no human labels): writes free-space masks.
    Label(label::LabelArgs),
    /// Score predicted masks against ground truth: CSV, summary, HTML report.
    Eval(eval::EvalArgs),
    /// Combine the per-shard run logs of label, predict or eval (`label-log.<I>-of-<N>.json`)
    /// into one report: counts, failures, per-stage timings, eval's mean and pooled IoU.
    Merge(merge::MergeArgs),
    /// Pick traversable training frames out of robot logs (ROS 1 .bag, ROS 2 .mcap) with the
    /// paper's rules; without topic flags, list the topics and suggest which to use.
    Positives(positives::PositivesArgs),
    /// Run the ROS 2 node's per-frame processing over robot logs (ROS 1 .bag, ROS 2 .mcap) and
    /// write one ROS 2 MCAP with the original topics plus /freespace/mask, /probability,
    /// /label_info (see ros2/README.md).
    Annotate(annotate::AnnotateArgs),
    /// Run a trained segmenter over photos and robot logs' image topics: masks, probabilities,
    /// overlays (resumable, parallel); `eval` scores its masks.
    Predict(predict::PredictArgs),
    /// Train a segmenter (SegFormer-B0) on photos and free-space masks; export ONNX + manifest.
    Train(train::TrainArgs),
    /// Label a folder, train the frozen-backbone head on those automatic masks and relabel every
    /// photo with it (self-training; no ground truth is read).
    SelfTrain(self_train::SelfTrainArgs),
    /// The paper's loop in one command: positives of robot logs (or folders of photos),
    /// teacher labels, a student by the deployed recipe, scored against the installed
    /// segmenter on held-out frames and installed if not worse (resumable; HTML report).
    Adapt(adapt::AdaptArgs),
    /// Write a simulated drive through a building as a ROS 2 MCAP (RGB, optional depth,
    /// CameraInfo, exact free-space masks, odometry, laser) with the rules' ground truth.
    SimDrive(sim_drive::SimDriveArgs),
    /// HTTP server: POST /segment, the browser demo, /healthz, /readyz, /metrics.
    Serve(serve::ServeArgs),
    /// ROS 2 node (no ROS installation needed): camera images in, free-space masks, probability,
    /// a latched LabelInfo, a ground occupancy grid and /diagnostics out (see ros2/README.md).
    Ros2(freespace_ros2::cli::Ros2Args),
    /// Model provisioning and checks.
    Models {
        #[command(subcommand)]
        command: models::ModelsCommand,
    },
    /// ONNX file utilities.
    Onnx {
        #[command(subcommand)]
        command: onnx::OnnxCommand,
    },
}

/// A closed stdout (`freespace eval … | head -1`) ends the command quietly with status 141, as a
/// shell reports SIGPIPE, instead of `println!`'s panic and backtrace.
fn exit_quietly_on_broken_pipe() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let msg = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("");
        if msg.starts_with("failed printing to stdout") && msg.contains("Broken pipe") {
            // process::exit skips destructors: remove the batch commands' scratch folders first.
            freespace_batch::scratch::cleanup_all();
            std::process::exit(141);
        }
        default(info)
    }));
}

fn main() -> Result<()> {
    exit_quietly_on_broken_pipe();
    match Cli::parse().command {
        // Exit codes for batch engines (freespace_batch::exit): 1 items failed, 2 usage, 3 storage.
        Command::Label(a) => fleet::finish(label::label(a)),
        Command::Merge(a) => fleet::finish(merge::run(a)),
        Command::Eval(a) => fleet::finish(eval::eval(a).map(|()| true)),
        Command::Positives(a) => fleet::finish(positives::run(a)),
        // Errors are one line (the file, what is there, the fix); exit codes as `label`'s.
        Command::Annotate(a) => fleet::finish(annotate::run(a)),
        Command::Predict(a) => {
            if !predict::run(a)? {
                std::process::exit(1);
            }
            Ok(())
        }
        Command::Train(a) => train::run(a),
        Command::SelfTrain(a) => self_train::run(a),
        Command::Adapt(a) => adapt::run(a),
        Command::SimDrive(a) => sim_drive::run(a),
        Command::Serve(a) => serve::run(a).context("freespace serve"),
        Command::Ros2(a) => freespace_ros2::cli::run(a).context("freespace ros2"),
        Command::Models { command } => models::run(command),
        Command::Onnx { command } => onnx::run(command),
    }
}
