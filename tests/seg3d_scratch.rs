//! Scratch diagnostics (temporary).
use std::path::Path;
use wheat3dgs::segment3d::*;
use wheat3dgs::sim::Preset;
use wheat3dgs::splat::ply::load_ply;
use wheat3dgs::splat::train::{self, BackendKind, TrainConfig};
use wheat3dgs::splat::SplatCamera;
use wheat3dgs::store::dataset::Dataset;

#[test]
#[ignore]
fn diag() {
    let preset: Preset = std::env::var("P").unwrap_or("tiny".into()).parse().unwrap();
    let steps: u64 = std::env::var("STEPS").unwrap_or("300".into()).parse().unwrap();
    let dir = Path::new("/tmp/seg3d_work").join(format!("{preset}_{steps}"));
    let data = dir.join("dataset");
    if !data.join("sparse/0").is_dir() { wheat3dgs::sim::write_dataset(preset, 1, &data).unwrap(); }
    let model = dir.join("model");
    if !model.join("gaussians.ply").is_file() {
        let cfg = TrainConfig { seed: 1, ..TrainConfig::for_steps(steps) };
        let m = train::train(&data, &model, &cfg, BackendKind::Cpu, |_| {}).unwrap();
        eprintln!("trained: {} G, psnr {:?}, {:.1}s", m.gaussians, m.psnr, m.time_s.total_s);
    }
    let g = load_ply(model.join("gaussians.ply")).unwrap().gaussians;
    let ds = Dataset::open(&data).unwrap();
    let n = g.len();
    let zs: Vec<f32> = (0..n).map(|i| g.positions[3*i+2]).collect();
    let mean = zs.iter().sum::<f32>() / n as f32;
    let scales: Vec<f32> = (0..n).map(|i| g.log_scales[3*i..3*i+3].iter().cloned().fold(f32::MIN, f32::max).exp()).collect();
    let mut s2 = scales.clone(); s2.sort_by(f32::total_cmp);
    eprintln!("N {n} zmean {mean:.3} max-scale median {:.4} p90 {:.4}", s2[n/2], s2[n*9/10]);
    let o = SegmentParams::default().render;
    let v = ds.views.iter().find(|v| !v.is_held_out()).unwrap();
    let cam = SplatCamera::from_view(v).unwrap();
    let vb = ViewBuffers::new(&g, &cam, &o).unwrap();
    let gm = ds.gt_masks(&v.name).unwrap().unwrap();
    let bits: Vec<MaskBits> = gm.instances.iter().map(|i| MaskBits::from_rle(&i.segmentation).unwrap()).collect();
    let layers = masks::label_layers(&bits, gm.width, gm.height);
    let sums: Vec<_> = layers.iter().map(|l| accumulate_labels(&vb, l, &o, None)).collect();
    let vc = ViewContribs::from_layers(&sums, bits.len());
    for (k, m) in bits.iter().enumerate() {
        let f = &vc.masks[k];
        let mut nfg = 0; let mut nfg_hi = 0; let mut best = 0.0f32;
        for (&i, &w) in f.ids.iter().zip(&f.values) {
            let tot = vc.total.get(i);
            let r = w / tot;
            best = best.max(r);
            if w > tot - w { nfg += 1; if zs[i as usize] >= mean { nfg_hi += 1; } }
        }
        eprintln!("mask {} area {} support {} fg {} fg_above_mean {} best-ratio {:.2}", gm.instances[k].id, m.area, f.len(), nfg, nfg_hi, best);
    }
}
