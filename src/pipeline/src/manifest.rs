//! Stage manifests: what makes `wheatd process` resumable and "nothing processed twice".
//!
//! After a stage has written its outputs, `<result>/stages/<stage>.json` records the stage's
//! **inputs** (one line each: options, and the size + CRC-32 of every input file) and its
//! **outputs** (path, size, CRC-32). On the next run a stage is skipped when its manifest lists
//! exactly the same inputs and every output is still there with the recorded size and
//! checksum; otherwise its manifest is deleted before it runs again, so a crash mid-stage
//! leaves no manifest and the stage is redone. A stage's inputs include the output digests of
//! the stages it reads, so a redone stage that reproduces the same bytes (every stage is
//! deterministic for a seed) does not invalidate the stages after it.
//!
//! CRC-32 detects truncated or changed files; it is not a defence against deliberate
//! tampering (nothing here is).

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use wheat3dgs_core::store::atomic::write_json;
use wheat3dgs_core::store::StoreError;

/// Schema id of a stage manifest.
pub const MANIFEST_SCHEMA: &str = "wheat3dgs.stage-manifest/1";

/// The folder an output path is relative to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Root {
    /// The dataset folder (detection writes `masks/` there, DESIGN.md §4).
    Dataset,
    /// The result folder.
    Result,
}

/// Size and CRC-32 of one file.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileDigest {
    pub root: Root,
    /// Relative to `root`, `/`-separated.
    pub path: String,
    pub size: u64,
    pub crc32: u32,
}

impl FileDigest {
    /// The digest of `root_dir/rel`.
    pub fn of(root: Root, root_dir: &Path, rel: &str) -> Result<FileDigest, StoreError> {
        let path = root_dir.join(rel);
        let mut f = std::fs::File::open(&path).map_err(|e| StoreError::io(&path, "cannot open", e))?;
        let mut h = crc32fast::Hasher::new();
        let mut buf = vec![0u8; 1 << 20];
        let mut size = 0u64;
        loop {
            let n = f.read(&mut buf).map_err(|e| StoreError::io(&path, "cannot read", e))?;
            if n == 0 {
                break;
            }
            size += n as u64;
            h.update(&buf[..n]);
        }
        Ok(FileDigest { root, path: rel.to_string(), size, crc32: h.finalize() })
    }

    /// One input line: `root/path size crc`.
    pub fn line(&self) -> String {
        let r = match self.root {
            Root::Dataset => "dataset",
            Root::Result => "result",
        };
        format!("{r}/{} {} {:08x}", self.path, self.size, self.crc32)
    }
}

/// Contents of `<result>/stages/<stage>.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageManifest {
    pub schema: String,
    pub stage: String,
    /// Wall-clock seconds the stage took when it ran.
    pub seconds: f64,
    pub inputs: Vec<String>,
    pub outputs: Vec<FileDigest>,
}

/// Where the manifest of `stage` lives.
pub fn manifest_path(result: &Path, stage: &str) -> PathBuf {
    result.join("stages").join(format!("{stage}.json"))
}

/// Reads the manifest of `stage`; `None` when absent or unreadable (the stage then runs).
pub fn read_manifest(result: &Path, stage: &str) -> Option<StageManifest> {
    let bytes = std::fs::read(manifest_path(result, stage)).ok()?;
    let m: StageManifest = serde_json::from_slice(&bytes).ok()?;
    (m.schema == MANIFEST_SCHEMA && m.stage == stage).then_some(m)
}

/// Whether every output of `m` is present with its recorded size and checksum.
pub fn outputs_intact(m: &StageManifest, dataset: &Path, result: &Path) -> bool {
    m.outputs.iter().all(|d| {
        let dir = match d.root {
            Root::Dataset => dataset,
            Root::Result => result,
        };
        // Cheap size check first, checksum only when the size matches.
        let p = dir.join(&d.path);
        std::fs::metadata(&p).is_ok_and(|md| md.len() == d.size)
            && FileDigest::of(d.root, dir, &d.path).is_ok_and(|now| now == *d)
    })
}

/// Writes a manifest atomically.
pub fn write_manifest(result: &Path, m: &StageManifest) -> Result<(), StoreError> {
    write_json(manifest_path(result, &m.stage), m)
}

/// Deletes the manifest of `stage` (before the stage runs again); absent is fine.
pub fn remove_manifest(result: &Path, stage: &str) -> Result<(), StoreError> {
    let p = manifest_path(result, stage);
    match std::fs::remove_file(&p) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(StoreError::io(&p, "cannot remove stage manifest", e)),
    }
}

/// Relative paths (`sub/name`) of the files directly in `root/sub` whose extension is `ext`,
/// sorted; an absent folder gives none.
pub fn files_in(root: &Path, sub: &str, ext: &str) -> Result<Vec<String>, StoreError> {
    let dir = root.join(sub);
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(&dir).map_err(|e| StoreError::io(&dir, "cannot list folder", e))? {
        let e = e.map_err(|e| StoreError::io(&dir, "cannot list folder", e))?;
        let p = e.path();
        if p.is_file() && p.extension().is_some_and(|x| x == ext) {
            if let Some(name) = p.file_name().and_then(|n| n.to_str()) {
                out.push(format!("{sub}/{name}"));
            }
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn digest_detects_changed_and_missing_outputs() {
        let dir = tempfile::tempdir().unwrap();
        let (ds, res) = (dir.path().join("ds"), dir.path().join("res"));
        std::fs::create_dir_all(ds.join("masks")).unwrap();
        std::fs::create_dir_all(&res).unwrap();
        std::fs::write(ds.join("masks/a.json"), b"{}").unwrap();
        std::fs::write(res.join("x.csv"), b"id\n1\n").unwrap();
        let outputs = vec![
            FileDigest::of(Root::Dataset, &ds, "masks/a.json").unwrap(),
            FileDigest::of(Root::Result, &res, "x.csv").unwrap(),
        ];
        assert_eq!(outputs[0].crc32, crc32fast::hash(b"{}"));
        assert_eq!(outputs[0].line(), format!("dataset/masks/a.json 2 {:08x}", crc32fast::hash(b"{}")));
        assert_eq!(outputs[1].size, 5);
        let m = StageManifest {
            schema: MANIFEST_SCHEMA.into(),
            stage: "traits".into(),
            seconds: 1.0,
            inputs: vec!["seed 1".into()],
            outputs,
        };
        write_manifest(&res, &m).unwrap();
        assert_eq!(read_manifest(&res, "traits").as_ref(), Some(&m));
        assert!(read_manifest(&res, "report").is_none());
        assert!(outputs_intact(&m, &ds, &res));
        // Same size, different bytes: caught by the checksum.
        std::fs::write(res.join("x.csv"), b"id\n2\n").unwrap();
        assert!(!outputs_intact(&m, &ds, &res));
        std::fs::write(res.join("x.csv"), b"id\n1\n").unwrap();
        assert!(outputs_intact(&m, &ds, &res));
        std::fs::remove_file(ds.join("masks/a.json")).unwrap();
        assert!(!outputs_intact(&m, &ds, &res));
        remove_manifest(&res, "traits").unwrap();
        remove_manifest(&res, "traits").unwrap();
        assert!(read_manifest(&res, "traits").is_none());
        assert_eq!(files_in(&ds, "masks", "json").unwrap(), Vec::<String>::new());
        assert_eq!(files_in(&res, "stages", "json").unwrap(), Vec::<String>::new());
        std::fs::write(ds.join("masks/b.json"), b"{}").unwrap();
        std::fs::write(ds.join("masks/a.png"), b"").unwrap();
        assert_eq!(files_in(&ds, "masks", "json").unwrap(), vec!["masks/b.json".to_string()]);
    }
}
