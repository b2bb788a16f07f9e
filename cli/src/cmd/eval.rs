//! `freespace eval`: scores predicted masks against ground truth with
//! [`freespace_labeller::eval`] and writes the CSV and the HTML report.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use freespace_labeller::eval::{evaluate_only, read_stem_list, write_file};

/// `freespace eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Predicted masks (`<stem>.png`).
    #[arg(long)]
    pred: PathBuf,
    /// Ground-truth masks (`<stem>.png`, 0 = not free, non-zero = free).
    #[arg(long)]
    gt: PathBuf,
    /// Ignore masks (non-zero = excluded from the metrics), optional per image.
    #[arg(long)]
    ignore: Option<PathBuf>,
    /// Per-image CSV (default: <pred>/eval.csv).
    #[arg(long)]
    csv: Option<PathBuf>,
    /// HTML report with overlays.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Photos for the report's overlays (`<stem>.png|jpg`).
    #[arg(long)]
    images: Option<PathBuf>,
    /// Only these stems (a file with one stem per line, e.g. a split's val.txt).
    #[arg(long)]
    list: Option<PathBuf>,
}

/// Runs `freespace eval`.
pub fn eval(a: EvalArgs) -> Result<()> {
    let only = a.list.as_deref().map(read_stem_list).transpose()?;
    let e = evaluate_only(&a.pred, &a.gt, a.ignore.as_deref(), only.as_deref())?;
    let csv = a.csv.clone().unwrap_or_else(|| a.pred.join("eval.csv"));
    write_file(&csv, e.csv().as_bytes())?;
    if let Some(r) = &a.report {
        write_file(r, e.html(&a.pred, &a.gt, a.images.as_deref(), 6).as_bytes())?;
        println!("report: {}", r.display());
    }
    println!("{}", e.summary_text());
    println!("per-image CSV: {}", csv.display());
    Ok(())
}
