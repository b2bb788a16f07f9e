//! Installing a trained segmenter folder into a models directory, with its provenance.

use std::path::{Path, PathBuf};

/// Why a model could not be installed.
#[derive(Debug, thiserror::Error)]
pub enum InstallError {
    /// The models directory cannot be created or written.
    #[error("the models directory {dir} is not writable ({source}); pass --models DIR or fix its permissions")]
    NotWritable {
        /// The models directory.
        dir: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The name is not a plain folder name.
    #[error("{0:?} is not a model folder name (letters, digits, '_', '-', '.'; not starting with '.')")]
    BadName(String),
    /// Copying or renaming failed.
    #[error("installing {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
}

/// Checks that `models_dir` can take a new model folder (creating it if needed), before any
/// work that would be lost if it cannot.
pub fn check_writable(models_dir: &Path) -> Result<(), InstallError> {
    let err = |source| InstallError::NotWritable {
        dir: models_dir.to_path_buf(),
        source,
    };
    std::fs::create_dir_all(models_dir).map_err(err)?;
    let probe = models_dir.join(format!(".freespace-install-{}", std::process::id()));
    std::fs::create_dir(&probe).map_err(err)?;
    let _ = std::fs::remove_dir(&probe);
    Ok(())
}

fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.'))
}

/// Copies the files of the segmenter folder `model` into `models_dir/name`, with
/// `provenance.json` holding `provenance`; returns the installed folder. An existing `name` is
/// replaced. The copy is staged in a hidden folder without its `manifest.toml` (so no model
/// listing sees it), renamed into place, and its manifest is renamed in last: a folder is a
/// model only once it is whole, and a run killed half-way leaves no half model behind.
pub fn install(
    model: &Path,
    models_dir: &Path,
    name: &str,
    provenance: &serde_json::Value,
) -> Result<PathBuf, InstallError> {
    if !valid_name(name) {
        return Err(InstallError::BadName(name.to_string()));
    }
    check_writable(models_dir)?;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| InstallError::Io { path, source }
    };
    const STAGED: &str = "manifest.toml.staged";
    let stage = models_dir.join(format!(".{name}.installing"));
    if stage.exists() {
        std::fs::remove_dir_all(&stage).map_err(io(&stage))?;
    }
    std::fs::create_dir(&stage).map_err(io(&stage))?;
    for e in std::fs::read_dir(model).map_err(io(model))? {
        let e = e.map_err(io(model))?;
        if e.file_type().map_err(io(&e.path()))?.is_file() {
            let to = if e.file_name() == "manifest.toml" {
                stage.join(STAGED)
            } else {
                stage.join(e.file_name())
            };
            std::fs::copy(e.path(), &to).map_err(io(&to))?;
        }
    }
    let p = stage.join("provenance.json");
    let text = serde_json::to_string_pretty(provenance).unwrap_or_else(|_| "{}".into());
    std::fs::write(&p, text + "\n").map_err(io(&p))?;
    let dest = models_dir.join(name);
    if dest.exists() {
        std::fs::remove_dir_all(&dest).map_err(io(&dest))?;
    }
    std::fs::rename(&stage, &dest).map_err(io(&dest))?;
    let staged = dest.join(STAGED);
    if staged.exists() {
        std::fs::rename(&staged, dest.join("manifest.toml")).map_err(io(&staged))?;
    }
    Ok(dest)
}

/// The UTC calendar date and time `[year, month, day, hour, minute, second]` of now, for the
/// dates in provenance files and model names (H. Hinnant's civil-from-days algorithm).
pub fn utc_now() -> [i64; 6] {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()) as i64;
    civil_utc(secs)
}

/// [`utc_now`] of `secs` seconds since 1970-01-01T00:00:00Z.
pub fn civil_utc(secs: i64) -> [i64; 6] {
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    [y, m, d, rem / 3600, rem / 60 % 60, rem % 60]
}

#[cfg(test)]
mod date_tests {
    #[test]
    fn civil_dates() {
        assert_eq!(super::civil_utc(0), [1970, 1, 1, 0, 0, 0]);
        // 2026-12-22T12:34:56Z and a leap day.
        assert_eq!(super::civil_utc(1_797_942_896), [2026, 12, 22, 12, 34, 56]);
        assert_eq!(super::civil_utc(951_782_400), [2000, 2, 29, 0, 0, 0]);
    }
}
