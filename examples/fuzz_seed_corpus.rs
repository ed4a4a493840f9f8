//! Writes the fuzz seed corpus, `fuzz/corpus/<target>/`, from the simulator's `tiny` plot
//! (seed 1), the shipped configs and hand-made small files (PLY in all three encodings,
//! COLMAP text and binary). Every seed is a valid input of its target (`tests/fuzz_corpus.rs`
//! checks that). Run from the repository root:
//! `cargo run --example fuzz_seed_corpus`.

use std::path::Path;

use wheat3dgs::fuzz::{corpus_dir, COLMAP_CAMERAS, COLMAP_IMAGES, COLMAP_POINTS};

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let tmp = tempfile::tempdir()?;
    let ds = tmp.path().join("tiny");
    wheat3dgs::sim::write_dataset(wheat3dgs::sim::Preset::Tiny, 1, &ds)?;
    let put = |target: &str, name: &str, bytes: &[u8]| -> anyhow::Result<()> {
        let d = corpus_dir(root, target);
        std::fs::create_dir_all(&d)?;
        std::fs::write(d.join(name), bytes)?;
        Ok(())
    };

    let pts: Vec<[f32; 3]> = vec![[0.1, -0.2, 0.3], [1.0, 2.0, 3.0], [-4.0, 0.5, 0.25]];
    put("ply_points", "binary_le.ply", &wheat3dgs::store::ply::ply_points_bytes(&pts))?;
    put(
        "ply_points",
        "ascii_extra.ply",
        b"ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0.1 0.2 0.3 255\n1 2 3 0\n3 0 1 1\n",
    )?;
    let mut be = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty uchar a\nend_header\n".to_vec();
    for (v, a) in [([1.0f64, 2.0, 3.0], 9u8), ([-4.0, 0.5, 0.25], 1)] {
        v.iter().for_each(|x| be.extend_from_slice(&x.to_be_bytes()));
        be.push(a);
    }
    put("ply_points", "binary_be.ply", &be)?;
    let head = std::fs::read_dir(ds.join("gt/heads"))?.next().expect("a head sample file")?.path();
    let samples = wheat3dgs::store::ply::read_ply_points(&head)?;
    put(
        "ply_points",
        "gt_head.ply",
        &wheat3dgs::store::ply::ply_points_bytes(&samples[..samples.len().min(64)]),
    )?;

    let mut g = Vec::new();
    wheat3dgs::splat::ply::write_ply(&mut g, &wheat3dgs::splat::model::Gaussians::with_len(3), None)?;
    put("gaussians_ply", "three.ply", &g)?;

    let with = |i: u8, body: &[u8]| [&[i][..], body].concat();
    for (i, text) in [COLMAP_CAMERAS, COLMAP_IMAGES, COLMAP_POINTS].iter().enumerate() {
        put("colmap_text", &format!("file{i}.txt"), &with(i as u8, text.as_bytes()))?;
    }
    let txt = tmp.path().join("colmap_txt");
    std::fs::create_dir_all(&txt)?;
    for (f, text) in
        ["cameras", "images", "points3D"].iter().zip([COLMAP_CAMERAS, COLMAP_IMAGES, COLMAP_POINTS])
    {
        std::fs::write(txt.join(format!("{f}.txt")), text)?;
    }
    let bin = tmp.path().join("colmap_bin");
    wheat3dgs::geometry::colmap::read_model_text(&txt)?.write_binary(&bin)?;
    for (i, f) in ["cameras", "images", "points3D"].iter().enumerate() {
        put(
            "colmap_binary",
            &format!("file{i}.bin"),
            &with(i as u8, &std::fs::read(bin.join(format!("{f}.bin")))?),
        )?;
    }

    put("transforms_json", "tiny.json", &std::fs::read(ds.join("transforms.json"))?)?;
    put("masks_json", "p1_c01.json", &std::fs::read(ds.join("gt/masks/p1_c01.json"))?)?;
    let two: Vec<_> = ["p1_c01", "p2_c05"]
        .iter()
        .map(|v| wheat3dgs::store::masks::ViewMasks::read(ds.join(format!("gt/masks/{v}.json"))))
        .collect::<Result<_, _>>()?;
    let coco = wheat3dgs::store::coco::CocoFile::from_views(&two, |v| format!("{v}.png"));
    put("coco_json", "two_views.json", &serde_json::to_vec(&coco)?)?;
    put("plot_json", "tiny.json", &std::fs::read(ds.join("plot.json"))?)?;
    put("heads_csv", "tiny.csv", &std::fs::read(ds.join("gt/heads.csv"))?)?;
    for f in ["demo.toml", "fip.toml", "webcam.toml"] {
        put("config_toml", f, &std::fs::read(root.join("config").join(f))?)?;
    }
    put("scan_command", "empty.json", b"{}")?;
    put("scan_command", "plot.json", br#"{"plot": "plot_07"}"#)?;

    let img = image::open(ds.join("images/p1_c01.png"))?.into_rgb8();
    let crop = image::imageops::crop_imm(&img, 0, 0, 24, 16).to_image();
    for (name, fmt) in [("crop.png", image::ImageFormat::Png), ("crop.jpg", image::ImageFormat::Jpeg)] {
        let mut b = std::io::Cursor::new(Vec::new());
        crop.write_to(&mut b, fmt)?;
        put("image", name, b.get_ref())?;
    }
    println!("wrote {}", root.join("fuzz/corpus").display());
    Ok(())
}
