//! File I/O shared by every module: errors that name the file, writes that
//! are atomic (a reader never sees half a file, a crash leaves the old one),
//! and JSON documents.

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum IoError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The file was read but its content is not what it must be.
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
}

/// Wraps an I/O error with the path it happened on: `.map_err(io::at(path))`.
pub fn at(path: &Path) -> impl FnOnce(std::io::Error) -> IoError + '_ {
    move |source| IoError::Io {
        path: path.to_owned(),
        source,
    }
}

/// A content error about `path`.
pub fn format_error(path: &Path, message: impl ToString) -> IoError {
    IoError::Format {
        path: path.to_owned(),
        message: message.to_string(),
    }
}

pub fn read_to_string(path: &Path) -> Result<String, IoError> {
    std::fs::read_to_string(path).map_err(at(path))
}

pub fn create_dir_all(path: &Path) -> Result<(), IoError> {
    std::fs::create_dir_all(path).map_err(at(path))
}

/// Renames `from` to `to`, naming `to` in the error.
pub fn rename(from: &Path, to: &Path) -> Result<(), IoError> {
    std::fs::rename(from, to).map_err(at(to))
}

/// Writes `path` through a temporary file in the same directory, filled by
/// `write` and renamed into place only when `write` succeeded.
pub fn atomic_write_with(
    path: &Path,
    write: impl FnOnce(&std::fs::File) -> std::io::Result<()>,
) -> Result<(), IoError> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let tmp = tempfile::NamedTempFile::new_in(dir).map_err(at(path))?;
    write(tmp.as_file()).map_err(at(path))?;
    tmp.persist(path).map_err(|e| IoError::Io {
        path: path.to_owned(),
        source: e.error,
    })?;
    Ok(())
}

/// Writes `bytes` to `path` atomically (see [`atomic_write_with`]).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    atomic_write_with(path, |mut file| std::io::Write::write_all(&mut file, bytes))
}

/// Writes `value` as pretty-printed JSON, atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), IoError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| format_error(path, e))?;
    atomic_write(path, text.as_bytes())
}

/// Reads a JSON document; a missing file or bad content names the path.
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T, IoError> {
    let text = read_to_string(path)?;
    serde_json::from_str(&text).map_err(|e| format_error(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_round_trips_and_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("v.json");
        write_json(&p, &vec![1.5f64, -2.0]).unwrap();
        assert_eq!(read_json::<Vec<f64>>(&p).unwrap(), [1.5, -2.0]);
        // Only the document is left: the temporary file was renamed.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);

        let missing = dir.path().join("missing.json");
        let e = read_json::<Vec<f64>>(&missing).unwrap_err();
        assert!(
            e.to_string().starts_with(&missing.display().to_string()),
            "{e}"
        );
        std::fs::write(&p, "[1.5, oops]").unwrap();
        let e = read_json::<Vec<f64>>(&p).unwrap_err();
        assert!(matches!(e, IoError::Format { .. }), "{e}");
        assert!(e.to_string().contains("v.json"), "{e}");
    }

    #[test]
    fn atomic_write_replaces_whole_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.txt");
        atomic_write(&p, b"first, longer").unwrap();
        atomic_write(&p, b"second").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"second");
        let e = atomic_write(&dir.path().join("no/such/dir/f.txt"), b"x").unwrap_err();
        assert!(e.to_string().contains("no/such/dir/f.txt"), "{e}");
    }
}
