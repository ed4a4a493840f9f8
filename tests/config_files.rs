//! The shipped configs: valid, and `config/demo.toml` describes exactly the simulated rig.
//!
//! Regenerate the camera section of `config/demo.toml` after changing the simulated rig with
//! `WHEAT_PRINT_DEMO_CAMERAS=1 cargo test --test config_files -- --nocapture`.

use std::path::Path;

use wheat3dgs::config::{CameraBackend, Config, PoseConfig};
use wheat3dgs::sim::{rig, Preset};

fn load(name: &str) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config").join(name);
    Config::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn demo_config_matches_the_simulated_rig() {
    if std::env::var_os("WHEAT_PRINT_DEMO_CAMERAS").is_some() {
        let k = rig::intrinsics(Preset::Small);
        for c in 1..=rig::N_CAMERAS {
            let p = PoseConfig::from_pose(&rig::camera_in_rig(c).unwrap());
            println!("[[rig.cameras]]\nnumber = {c}\nbackend = \"mock\"\nserial = \"SIM-{c:04}\"\nmodel = \"simulated DFK 38UX304\"");
            println!(
                "intrinsics = {{ width = {}, height = {}, fx = {:?}, fy = {:?}, cx = {:?}, cy = {:?} }}",
                k.width, k.height, k.fx, k.fy, k.cx, k.cy
            );
            println!(
                "pose = {{ rotation_wxyz = {:?}, translation = {:?} }}\n",
                p.rotation_wxyz, p.translation
            );
        }
    }
    let cfg = load("demo.toml");
    assert_eq!(cfg.rig.cameras.len(), rig::N_CAMERAS as usize);
    let k = rig::intrinsics(Preset::Small);
    for c in &cfg.rig.cameras {
        assert_eq!(c.backend, CameraBackend::Mock);
        let want = rig::camera_in_rig(c.number).expect("camera number of the simulated rig");
        let got = c.pose.to_pose();
        // Tolerances: poses are printed with round-trip precision; 1e-9 covers re-normalisation.
        assert!((got.rotation.matrix() - want.rotation.matrix()).norm() < 1e-9, "camera {}", c.number);
        assert!((got.translation - want.translation).norm() < 1e-9, "camera {}", c.number);
        assert_eq!((c.intrinsics.width, c.intrinsics.height), (k.width, k.height));
        assert!((c.intrinsics.fx - k.fx).abs() < 1e-9 && (c.intrinsics.cx - k.cx).abs() < 1e-9);
    }
    let plot = &cfg.plots[0];
    let positions = rig::rig_positions(&plot.plot_info());
    for (got, want) in plot.positions.iter().zip(positions) {
        assert!((nalgebra::Vector3::from(*got) - want).norm() < 1e-9, "{got:?} vs {want}");
    }
}

#[test]
fn fip_template_is_the_real_rig() {
    let cfg = load("fip.toml");
    assert_eq!(cfg.rig.cameras.len(), 12);
    for c in &cfg.rig.cameras {
        assert_eq!((c.intrinsics.width, c.intrinsics.height), (3912, 2960));
        // 35 mm lens on 3.45 µm pixels.
        assert!((c.intrinsics.fx - 10129.0).abs() < 50.0);
    }
    for p in &cfg.plots {
        let d1 = nalgebra::Vector3::from(p.positions[1]) - nalgebra::Vector3::from(p.positions[0]);
        let d2 = nalgebra::Vector3::from(p.positions[2]) - nalgebra::Vector3::from(p.positions[1]);
        assert!((d1.norm() - 0.25).abs() < 1e-9 && (d2.norm() - 0.25).abs() < 1e-9);
        assert!(d1.cross(&d2).norm() < 1e-12, "positions must be collinear");
    }
}
