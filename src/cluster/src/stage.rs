//! Moving folders between this computer and the cluster's shared file system, atomically and
//! verified: every file's SHA-256 goes into a manifest in `sha256sum` format (`<hex>  <path>`,
//! paths relative to the folder), so the job script checks its input with `sha256sum -c` and
//! writes its result's manifest the same way, and the daemon checks what comes back.
//!
//! A copy goes to `.<name>.partial` beside its destination, is verified against the source's
//! hashes, and only then renamed into place: a reader never sees a half-copied folder, and a
//! crash leaves a `.partial` that the next copy replaces.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

/// What went wrong staging or fetching.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("{path}: {msg}")]
    Io { path: PathBuf, msg: String },
    /// A file's content differs from its manifest (or is missing, or is not in it).
    #[error("{path}: checksum mismatch: {msg}")]
    Mismatch { path: PathBuf, msg: String },
}

fn io(path: &Path, what: &str, e: std::io::Error) -> StageError {
    StageError::Io { path: path.to_path_buf(), msg: format!("{what}: {e}") }
}

/// File path (relative, `/`-separated) → SHA-256 in lowercase hex.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Manifest {
    pub files: BTreeMap<String, String>,
}

impl Manifest {
    /// `sha256sum` format, one line per file, sorted by path.
    pub fn to_text(&self) -> String {
        self.files.iter().map(|(p, h)| format!("{h}  {p}\n")).collect()
    }

    /// Reads `sha256sum` output (text mode `  ` or binary mode ` *`; a leading `./` is dropped).
    pub fn parse(text: &str, path: &Path) -> Result<Manifest, StageError> {
        let mut files = BTreeMap::new();
        for (n, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let bad = || StageError::Mismatch {
                path: path.to_path_buf(),
                msg: format!("line {} is not `<sha256>  <file>`", n + 1),
            };
            let (hash, name) = line.split_once(' ').ok_or_else(bad)?;
            let name = name.strip_prefix(' ').or_else(|| name.strip_prefix('*')).ok_or_else(bad)?;
            if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) || name.is_empty() {
                return Err(bad());
            }
            let name = name.strip_prefix("./").unwrap_or(name);
            if name.split('/').any(|c| c == ".." || c.is_empty()) {
                return Err(bad());
            }
            files.insert(name.to_string(), hash.to_ascii_lowercase());
        }
        Ok(Manifest { files })
    }

    /// Reads a manifest file.
    pub fn read(path: &Path) -> Result<Manifest, StageError> {
        let text = fs::read_to_string(path).map_err(|e| io(path, "cannot read manifest", e))?;
        Manifest::parse(&text, path)
    }

    /// Total bytes are not kept; the number of files is.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }
}

/// SHA-256 of one file.
pub fn sha256_file(path: &Path) -> Result<String, StageError> {
    let mut f = fs::File::open(path).map_err(|e| io(path, "cannot open", e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf).map_err(|e| io(path, "cannot read", e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Every regular file under `dir` (relative `/` paths, sorted), skipping top-level entries in
/// `skip`. Names `sha256sum` would escape (backslash, newline) are refused.
fn list_files(dir: &Path, skip: &[&str]) -> Result<Vec<String>, StageError> {
    fn walk(root: &Path, rel: &str, out: &mut Vec<String>, skip: &[&str]) -> Result<(), StageError> {
        let here = if rel.is_empty() { root.to_path_buf() } else { root.join(rel) };
        let rd = fs::read_dir(&here).map_err(|e| io(&here, "cannot list", e))?;
        for entry in rd {
            let entry = entry.map_err(|e| io(&here, "cannot list", e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if rel.is_empty() && skip.contains(&name.as_str()) {
                continue;
            }
            if name.contains(['\\', '\n', '\r']) {
                return Err(StageError::Io {
                    path: entry.path(),
                    msg: "file name not allowed in a manifest".into(),
                });
            }
            let r = if rel.is_empty() { name } else { format!("{rel}/{name}") };
            let ft = entry.file_type().map_err(|e| io(&entry.path(), "cannot stat", e))?;
            if ft.is_dir() {
                walk(root, &r, out, skip)?;
            } else if ft.is_file() {
                out.push(r);
            }
            // Symlinks and special files are not part of a dataset or result.
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, "", &mut out, skip)?;
    out.sort();
    Ok(out)
}

/// The manifest of every file under `dir` (top-level entries in `skip` left out).
pub fn manifest_of(dir: &Path, skip: &[&str]) -> Result<Manifest, StageError> {
    let mut files = BTreeMap::new();
    for rel in list_files(dir, skip)? {
        let h = sha256_file(&dir.join(&rel))?;
        files.insert(rel, h);
    }
    Ok(Manifest { files })
}

/// Checks `dir` against `manifest`: every listed file present with its hash, and (when
/// `exact`) no other file.
pub fn verify(dir: &Path, manifest: &Manifest, exact: bool) -> Result<(), StageError> {
    for (rel, want) in &manifest.files {
        let p = dir.join(rel);
        if !p.is_file() {
            return Err(StageError::Mismatch { path: p, msg: "missing".into() });
        }
        let got = sha256_file(&p)?;
        if &got != want {
            return Err(StageError::Mismatch { path: p, msg: format!("sha256 {got}, manifest says {want}") });
        }
    }
    if exact {
        no_unlisted_files(dir, manifest)?;
    }
    Ok(())
}

/// Every file under `dir` is in `manifest` (names only; nothing is read).
fn no_unlisted_files(dir: &Path, manifest: &Manifest) -> Result<(), StageError> {
    for rel in list_files(dir, &[])? {
        if !manifest.files.contains_key(&rel) {
            return Err(StageError::Mismatch { path: dir.join(rel), msg: "not in the manifest".into() });
        }
    }
    Ok(())
}

fn copy_file_synced(src: &Path, dst: &Path) -> Result<(), StageError> {
    if let Some(parent) = dst.parent() {
        fs::create_dir_all(parent).map_err(|e| io(parent, "cannot create folder", e))?;
    }
    let mut from = fs::File::open(src).map_err(|e| io(src, "cannot open", e))?;
    let mut to = fs::File::create(dst).map_err(|e| io(dst, "cannot create", e))?;
    std::io::copy(&mut from, &mut to).map_err(|e| io(dst, "cannot copy", e))?;
    to.flush().map_err(|e| io(dst, "cannot write", e))?;
    to.sync_all().map_err(|e| io(dst, "cannot fsync", e))
}

fn sync_dir(dir: &Path) {
    if let Ok(f) = fs::File::open(dir) {
        let _ = f.sync_all();
    }
}

/// Copies the files of `manifest` from `src` to `dst` (replacing `dst`): into
/// `.<name>.partial` beside it, each copied file's hash checked against the manifest, then
/// renamed into place.
pub fn copy_verified(src: &Path, manifest: &Manifest, dst: &Path) -> Result<(), StageError> {
    let parent = dst.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = dst
        .file_name()
        .ok_or_else(|| StageError::Io { path: dst.to_path_buf(), msg: "destination has no name".into() })?
        .to_string_lossy()
        .into_owned();
    fs::create_dir_all(parent).map_err(|e| io(parent, "cannot create folder", e))?;
    let partial = parent.join(format!(".{name}.partial"));
    if partial.exists() {
        fs::remove_dir_all(&partial).map_err(|e| io(&partial, "cannot remove a stale partial copy", e))?;
    }
    let copied = manifest.files.keys().try_for_each(|rel| {
        let from = src.join(rel);
        if !from.is_file() {
            return Err(StageError::Mismatch { path: from, msg: "missing".into() });
        }
        copy_file_synced(&from, &partial.join(rel))
    });
    if let Err(e) = copied.and_then(|()| verify(&partial, manifest, true)) {
        let _ = fs::remove_dir_all(&partial);
        return Err(e);
    }
    let old = parent.join(format!(".{name}.old"));
    if dst.exists() {
        if old.exists() {
            fs::remove_dir_all(&old).map_err(|e| io(&old, "cannot remove", e))?;
        }
        fs::rename(dst, &old).map_err(|e| io(dst, "cannot move the previous copy aside", e))?;
    }
    fs::rename(&partial, dst).map_err(|e| io(dst, "cannot rename the copy into place", e))?;
    sync_dir(parent);
    if old.exists() {
        let _ = fs::remove_dir_all(&old);
    }
    Ok(())
}

/// Stages `src` as `<dir>/<name>/` with its manifest `<dir>/<name>.sha256`, both atomic.
/// Top-level entries of `src` in `skip` stay behind. Returns the manifest.
///
/// Already staged with the same content (a restart): nothing is copied again.
pub fn stage(src: &Path, dir: &Path, name: &str, skip: &[&str]) -> Result<Manifest, StageError> {
    let manifest = manifest_of(src, skip)?;
    let dst = dir.join(name);
    let mpath = dir.join(format!("{name}.sha256"));
    if let Ok(existing) = Manifest::read(&mpath) {
        if existing == manifest && verify(&dst, &manifest, true).is_ok() {
            tracing::debug!(dst = %dst.display(), files = manifest.len(), "already staged");
            return Ok(manifest);
        }
    }
    copy_verified(src, &manifest, &dst)?;
    wheat3dgs_core::store::atomic::write_atomic(&mpath, manifest.to_text().as_bytes())
        .map_err(|e| StageError::Io { path: mpath.clone(), msg: e.to_string() })?;
    Ok(manifest)
}

/// Fetches a folder a job wrote, `<dir>/<name>/` with its manifest `<dir>/<name>.sha256`,
/// into `dst`: the source must hold exactly the manifest's files (names), the copy is checked
/// against the manifest's hashes (so a corrupted source is caught without reading it twice),
/// then renamed into place.
pub fn fetch(dir: &Path, name: &str, dst: &Path) -> Result<Manifest, StageError> {
    let src = dir.join(name);
    let manifest = Manifest::read(&dir.join(format!("{name}.sha256")))?;
    if manifest.is_empty() {
        return Err(StageError::Mismatch { path: src, msg: "the manifest lists no file".into() });
    }
    no_unlisted_files(&src, &manifest)?;
    copy_verified(&src, &manifest, dst)?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tree(root: &Path) {
        fs::create_dir_all(root.join("images")).unwrap();
        fs::create_dir_all(root.join("rejected")).unwrap();
        fs::write(root.join("plot.json"), b"{}").unwrap();
        fs::write(root.join("images/p1_c01.png"), vec![7u8; 100_000]).unwrap();
        fs::write(root.join("rejected/p1_c02.png"), b"blurred").unwrap();
    }

    #[test]
    fn manifest_is_sha256sum_format_and_reads_back() {
        let d = tempfile::tempdir().unwrap();
        tree(d.path());
        let m = manifest_of(d.path(), &["rejected"]).unwrap();
        assert_eq!(m.files.keys().collect::<Vec<_>>(), ["images/p1_c01.png", "plot.json"]);
        // sha256("{}"), as `printf '{}' | sha256sum` prints it.
        assert_eq!(m.files["plot.json"], "44136fa355b3678a1146ad16f7e8649e94fb4fc21fe77e8310c060f61caaff8a");
        let back = Manifest::parse(&m.to_text(), Path::new("m")).unwrap();
        assert_eq!(back, m);
        // `sha256sum` run from inside the folder prints `./` paths; binary mode prints `*`.
        let dotted = m.to_text().replace("  ", "  ./").replace("  ./images", " *images");
        assert_eq!(Manifest::parse(&dotted, Path::new("m")).unwrap(), m);
        for bad in ["abc  x\n", &format!("{}  ../etc/passwd\n", "a".repeat(64)), "no-separator\n"] {
            assert!(Manifest::parse(bad, Path::new("m")).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn stage_then_fetch_round_trips_and_skips_what_it_is_told() {
        let d = tempfile::tempdir().unwrap();
        let src = d.path().join("dataset");
        tree(&src);
        let shared = d.path().join("shared");
        let m = stage(&src, &shared, "dataset", &["rejected"]).unwrap();
        assert!(!shared.join("dataset/rejected").exists());
        assert!(!shared.join(".dataset.partial").exists());
        verify(&shared.join("dataset"), &m, true).unwrap();
        // Staging again with the same content copies nothing (the file's mtime stays).
        let t0 = fs::metadata(shared.join("dataset/plot.json")).unwrap().modified().unwrap();
        stage(&src, &shared, "dataset", &["rejected"]).unwrap();
        assert_eq!(fs::metadata(shared.join("dataset/plot.json")).unwrap().modified().unwrap(), t0);
        let back = d.path().join("local/result");
        fetch(&shared, "dataset", &back).unwrap();
        assert_eq!(fs::read(back.join("images/p1_c01.png")).unwrap(), vec![7u8; 100_000]);
    }

    #[test]
    fn a_corrupted_or_extra_file_is_refused_and_the_destination_is_left_alone() {
        let d = tempfile::tempdir().unwrap();
        let src = d.path().join("result");
        tree(&src);
        let m = manifest_of(&src, &[]).unwrap();
        fs::write(d.path().join("result.sha256"), m.to_text()).unwrap();
        let dst = d.path().join("local");
        fs::create_dir_all(&dst).unwrap();
        fs::write(dst.join("keep.txt"), b"previous result").unwrap();

        fs::write(src.join("plot.json"), b"{\"tampered\":1}").unwrap();
        let e = fetch(d.path(), "result", &dst).unwrap_err();
        assert!(matches!(e, StageError::Mismatch { .. }), "{e}");
        assert!(e.to_string().contains("plot.json: checksum mismatch"), "{e}");
        assert_eq!(fs::read(dst.join("keep.txt")).unwrap(), b"previous result");

        fs::write(src.join("plot.json"), b"{}").unwrap();
        fs::write(src.join("stray.bin"), b"x").unwrap();
        let e = fetch(d.path(), "result", &dst).unwrap_err();
        assert!(e.to_string().contains("not in the manifest"), "{e}");
        fs::remove_file(src.join("stray.bin")).unwrap();
        fs::remove_file(src.join("images/p1_c01.png")).unwrap();
        assert!(fetch(d.path(), "result", &dst).unwrap_err().to_string().contains("missing"));
        assert_eq!(fs::read(dst.join("keep.txt")).unwrap(), b"previous result");
    }
}
