//! `freespace-ros2`: the node on its own until `freespace ros2` is wired into the CLI.

use clap::Parser;

#[derive(Parser)]
#[command(name = "freespace-ros2", version, about = "freespace ROS 2 node: camera images in, free-space masks out")]
struct Cli {
    #[command(flatten)]
    args: freespace_ros2::cli::Ros2Args,
}

fn main() -> anyhow::Result<()> {
    freespace_ros2::cli::run(Cli::parse().args)
}
