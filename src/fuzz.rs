//! Fuzz harnesses: every parser of outside input behind one signature, `fn(&Harness, &[u8])`,
//! so that the `cargo fuzz` targets (`fuzz/fuzz_targets/`, libFuzzer, for long local runs,
//! through [`fuzz_one`]) and the bounded, seeded corpus-and-mutation test of the suite
//! (`tests/fuzz_corpus.rs`) drive the same code.
//!
//! A harness returns the parser's error as its one-line message; a panic, a hang or a
//! multi-line error is the finding. Parsers that read files get the bytes written to a scratch
//! file first, so the whole entry point — the one the CLI and the daemon call — is exercised.
//! The seed corpus is `fuzz/corpus/<target>/` (written by `examples/fuzz_seed_corpus.rs`).

use std::path::{Path, PathBuf};

use crate::store;

/// Scratch space of the harnesses and the fixed parts of multi-file inputs.
pub struct Harness {
    dir: tempfile::TempDir,
}

/// One fuzz target: a name (its corpus folder and `cargo fuzz` target) and its harness.
pub struct Target {
    pub name: &'static str,
    pub run: fn(&Harness, &[u8]) -> Result<(), String>,
}

/// Every target. COLMAP inputs are one byte choosing the file (0 cameras, 1 images, 2 points)
/// followed by its content; the other two files are a small valid model.
pub const TARGETS: &[Target] = &[
    Target { name: "ply_points", run: ply_points },
    Target { name: "gaussians_ply", run: gaussians_ply },
    Target { name: "colmap_text", run: colmap_text },
    Target { name: "colmap_binary", run: colmap_binary },
    Target { name: "transforms_json", run: transforms_json },
    Target { name: "masks_json", run: masks_json },
    Target { name: "coco_json", run: coco_json },
    Target { name: "plot_json", run: plot_json },
    Target { name: "heads_csv", run: heads_csv },
    Target { name: "config_toml", run: config_toml },
    Target { name: "scan_command", run: scan_command },
    Target { name: "image", run: image_decode },
];

/// Runs target `name` on `data` as a coverage-guided fuzzer calls it (`fuzz/fuzz_targets/`):
/// one harness per thread; a rejection that is not one non-empty line is a finding and panics,
/// like a panic of the parser itself.
pub fn fuzz_one(name: &str, data: &[u8]) {
    thread_local!(static HARNESS: Harness = Harness::new().expect("a scratch folder for the harness"));
    let t = target(name).unwrap_or_else(|| panic!("no fuzz target {name:?}"));
    HARNESS.with(|h| {
        if let Err(e) = (t.run)(h, data) {
            assert!(!e.trim().is_empty() && !e.contains('\n'), "{name}: error not one line: {e:?}");
        }
    });
}

/// The target called `name`.
pub fn target(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

/// The small valid COLMAP model the COLMAP harnesses complete their input with.
pub const COLMAP_CAMERAS: &str =
    "# Camera list\n1 PINHOLE 64 48 50 50 32 24\n2 SIMPLE_RADIAL 64 48 50 32 24 0.01\n";
/// Images of [`COLMAP_CAMERAS`]: two views, each with its (empty) points line.
pub const COLMAP_IMAGES: &str =
    "1 1 0 0 0 0.1 0 2 1 p1_c01.png\n\n2 0.7071067811865476 0 0.7071067811865476 0 0 0.2 2 2 p1_c02.png\n\n";
/// Points of [`COLMAP_CAMERAS`].
pub const COLMAP_POINTS: &str = "1 0.1 -0.2 0.3 10 200 30 0.5 1 0 2 0\n7 0.25 2e-9 -5.25 255 0 1 0\n";

const COLMAP_FILES: [&str; 3] = ["cameras", "images", "points3D"];

fn msg(e: impl std::fmt::Display) -> String {
    e.to_string()
}

impl Harness {
    /// A harness with its own scratch folder (removed on drop).
    pub fn new() -> std::io::Result<Harness> {
        let dir = tempfile::tempdir()?;
        let h = Harness { dir };
        for (d, bin) in [("colmap_text", false), ("colmap_binary", true)] {
            std::fs::create_dir_all(h.path(d))?;
            let base = h.path(&format!("{d}_base"));
            std::fs::create_dir_all(&base)?;
            for (f, text) in COLMAP_FILES.iter().zip([COLMAP_CAMERAS, COLMAP_IMAGES, COLMAP_POINTS]) {
                std::fs::write(base.join(format!("{f}.txt")), text)?;
            }
            if bin {
                let model = crate::geometry::colmap::read_model_text(&base).map_err(std::io::Error::other)?;
                let b = h.path("colmap_binary_bin");
                model.write_binary(&b).map_err(std::io::Error::other)?;
                std::fs::remove_dir_all(&base)?;
                std::fs::rename(&b, &base)?;
            }
        }
        Ok(h)
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// Writes `data` to the scratch file `name` and returns its path.
    fn file(&self, name: &str, data: &[u8]) -> Result<PathBuf, String> {
        let p = self.path(name);
        std::fs::write(&p, data).map_err(msg)?;
        Ok(p)
    }

    /// A COLMAP folder of kind `d` whose file chosen by `data[0]` holds `data[1..]`.
    fn colmap(&self, d: &str, ext: &str, data: &[u8]) -> Result<PathBuf, String> {
        let (&which, body) = data.split_first().ok_or("empty input")?;
        let dir = self.path(d);
        let base = self.path(&format!("{d}_base"));
        for (i, f) in COLMAP_FILES.iter().enumerate() {
            let name = format!("{f}.{ext}");
            if i == usize::from(which) % 3 {
                std::fs::write(dir.join(&name), body).map_err(msg)?;
            } else {
                std::fs::copy(base.join(&name), dir.join(&name)).map_err(msg)?;
            }
        }
        Ok(dir)
    }
}

fn ply_points(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("points.ply", data)?;
    store::ply::read_ply_points(&p).map(drop).map_err(msg)
}

fn gaussians_ply(_: &Harness, data: &[u8]) -> Result<(), String> {
    let d = crate::splat::ply::read_ply(std::io::BufReader::new(data)).map_err(msg)?;
    d.gaussians.validate().map_err(msg)
}

fn colmap_text(h: &Harness, data: &[u8]) -> Result<(), String> {
    let dir = h.colmap("colmap_text", "txt", data)?;
    crate::geometry::colmap::read_model(&dir).map(drop).map_err(msg)
}

fn colmap_binary(h: &Harness, data: &[u8]) -> Result<(), String> {
    let dir = h.colmap("colmap_binary", "bin", data)?;
    crate::geometry::colmap::read_model(&dir).map(drop).map_err(msg)
}

fn transforms_json(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("transforms.json", data)?;
    crate::geometry::nerfstudio::read_transforms(&p).map(drop).map_err(msg)
}

fn masks_json(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("masks.json", data)?;
    let m = store::masks::ViewMasks::read(&p).map_err(msg)?;
    for i in &m.instances {
        i.segmentation.decode().map_err(msg)?;
    }
    Ok(())
}

fn coco_json(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("masks.coco.json", data)?;
    let views = store::coco::CocoFile::read(&p).map_err(msg)?.to_views(&p).map_err(msg)?;
    for v in &views {
        for i in &v.instances {
            i.segmentation.decode().map_err(msg)?;
        }
    }
    Ok(())
}

fn plot_json(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("plot.json", data)?;
    store::plot::PlotInfo::read(&p).map(drop).map_err(msg)
}

fn heads_csv(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("heads.csv", data)?;
    store::heads::read_heads_csv(&p).map(drop).map_err(msg)
}

fn config_toml(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("wheatd.toml", data)?;
    crate::config::Config::load(&p).map(drop).map_err(msg)
}

fn scan_command(_: &Harness, data: &[u8]) -> Result<(), String> {
    use crate::publish::command::{parse_scan_command, DEFAULT_MAX_COMMAND_BYTES};
    parse_scan_command(data, false, DEFAULT_MAX_COMMAND_BYTES).map(drop)
}

/// The decoding `Dataset::load_image` does (`store::dataset::decode_image`).
fn image_decode(h: &Harness, data: &[u8]) -> Result<(), String> {
    let p = h.file("image", data)?;
    store::dataset::decode_image(&p).map(drop).map_err(msg)
}

/// Where the checked-in seed corpus of `target` lives, under the repository root `root`.
pub fn corpus_dir(root: &Path, target: &str) -> PathBuf {
    root.join("fuzz/corpus").join(target)
}
