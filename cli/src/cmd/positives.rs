//! `freespace positives`: the robot-log frame picker of `freespace_logs` (its own arguments and
//! report); exit code 1 when it reports a failure, 2 on an error.

use anyhow::Result;

pub use freespace_logs::cli::PositivesArgs;

/// Runs `freespace positives`.
pub fn run(a: PositivesArgs) -> Result<()> {
    match freespace_logs::cli::run(a) {
        Ok(code) => {
            if code != std::process::ExitCode::SUCCESS {
                std::process::exit(1);
            }
            Ok(())
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
}
