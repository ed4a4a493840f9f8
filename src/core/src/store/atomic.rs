//! Atomic file writes: temp file in the same folder, write, fsync, rename, fsync the folder.
//!
//! A reader (or a crash) sees either the old file or the complete new one, never a torn write.
//! Also the small read helpers that turn I/O and JSON failures into [`StoreError`]s naming the
//! file.

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::de::DeserializeOwned;
use serde::Serialize;

use super::error::{Result, StoreError};

/// Distinguishes temp files of concurrent writers within one process.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `bytes` to `path` atomically. Missing parent folders are created.
///
/// The bytes go to a temp file `.<name>.tmp.<pid>.<n>` in the same folder, which is fsynced and
/// renamed over `path`; then the folder is fsynced so the rename itself is durable. On failure
/// the temp file is removed and `path` is left as it was.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    let path = path.as_ref();
    let name =
        path.file_name().ok_or_else(|| StoreError::invalid(path, "cannot write: path has no file name"))?;
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    fs::create_dir_all(&dir).map_err(|e| StoreError::io(&dir, "cannot create folder", e))?;
    let n = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".{}.tmp.{}.{}", name.to_string_lossy(), std::process::id(), n));
    let result = write_and_sync(&tmp, bytes).and_then(|()| {
        fs::rename(&tmp, path).map_err(|e| StoreError::io(path, "cannot rename temp file into place", e))
    });
    if result.is_err() {
        // Best effort: the temp file may not exist if creating it failed.
        let _ = fs::remove_file(&tmp);
        return result;
    }
    sync_dir(&dir)
}

fn write_and_sync(tmp: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(tmp)
        .map_err(|e| StoreError::io(tmp, "cannot create temp file", e))?;
    f.write_all(bytes).map_err(|e| StoreError::io(tmp, "cannot write", e))?;
    f.sync_all().map_err(|e| StoreError::io(tmp, "cannot fsync", e))
}

/// Fsyncs a folder so that renames and creations inside it are durable (no-op off Unix).
pub fn sync_dir(dir: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        let d = fs::File::open(dir).map_err(|e| StoreError::io(dir, "cannot open folder", e))?;
        d.sync_all().map_err(|e| StoreError::io(dir, "cannot fsync folder", e))?;
    }
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Writes UTF-8 text atomically.
pub fn write_text(path: impl AsRef<Path>, text: &str) -> Result<()> {
    write_atomic(path, text.as_bytes())
}

/// Serialises `value` as pretty JSON (two-space indent, trailing newline) and writes it
/// atomically. Output is byte-deterministic: struct fields in declaration order, floats in
/// serde_json's shortest round-trip form.
pub fn write_json<T: Serialize + ?Sized>(path: impl AsRef<Path>, value: &T) -> Result<()> {
    let path = path.as_ref();
    let mut bytes =
        serde_json::to_vec_pretty(value).map_err(|err| StoreError::Json { path: path.to_path_buf(), err })?;
    bytes.push(b'\n');
    write_atomic(path, &bytes)
}

/// Reads a whole file.
pub fn read_bytes(path: impl AsRef<Path>) -> Result<Vec<u8>> {
    let path = path.as_ref();
    fs::read(path).map_err(|e| StoreError::io(path, "cannot read", e))
}

/// Reads a whole UTF-8 text file.
pub fn read_text(path: impl AsRef<Path>) -> Result<String> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    String::from_utf8(bytes).map_err(|e| {
        StoreError::invalid(
            path,
            format!("not UTF-8 text (invalid byte at offset {})", e.utf8_error().valid_up_to()),
        )
    })
}

/// Reads and deserialises a JSON file.
pub fn read_json<T: DeserializeOwned>(path: impl AsRef<Path>) -> Result<T> {
    let path = path.as_ref();
    let bytes = read_bytes(path)?;
    serde_json::from_slice(&bytes).map_err(|err| StoreError::Json { path: path.to_path_buf(), err })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_atomic_replaces_content_and_leaves_no_temp_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/dir/file.txt");
        write_atomic(&p, b"first").unwrap();
        write_atomic(&p, b"second").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"second");
        let names: Vec<_> = fs::read_dir(p.parent().unwrap())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert_eq!(names, vec!["file.txt".to_string()]);
    }

    #[test]
    fn write_atomic_into_a_file_path_fails_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let blocker = dir.path().join("blocker");
        fs::write(&blocker, b"x").unwrap();
        let err = write_atomic(blocker.join("f.txt"), b"y").unwrap_err().to_string();
        assert!(err.contains("blocker"), "{err}");
        assert!(!err.contains('\n'), "{err}");
    }

    #[test]
    fn json_round_trip_and_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("v.json");
        write_json(&p, &vec![1.5f64, 0.1, 1e-300]).unwrap();
        let back: Vec<f64> = read_json(&p).unwrap();
        assert_eq!(back, vec![1.5, 0.1, 1e-300]);
        assert!(fs::read_to_string(&p).unwrap().ends_with("]\n"));

        fs::write(&p, b"{ not json").unwrap();
        let err = read_json::<Vec<f64>>(&p).unwrap_err().to_string();
        assert!(err.contains("v.json: malformed JSON"), "{err}");
        let err = read_text(dir.path().join("missing.txt")).unwrap_err().to_string();
        assert!(err.contains("missing.txt: cannot read"), "{err}");
    }
}
