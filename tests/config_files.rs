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

/// `config/webcam.toml` describes one UVC webcam; the `v4l2` table is required for, and only
/// allowed on, `backend = "v4l2"`, and its size must match the intrinsics.
#[test]
fn webcam_config_is_one_v4l2_camera_and_its_table_is_checked() {
    let cfg = load("webcam.toml");
    assert_eq!(cfg.rig.cameras.len(), 1);
    let c = &cfg.rig.cameras[0];
    assert_eq!(c.backend, CameraBackend::V4l2);
    let s = wheat3dgs::cameras::v4l2_settings(c).expect("v4l2 table");
    assert_eq!(s.device, "/dev/video0");
    assert_eq!(s.size(), Some((c.intrinsics.width, c.intrinsics.height)), "size from the intrinsics");

    let text = std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/webcam.toml"))
        .expect("readable");
    let line = text.lines().find(|l| l.starts_with("v4l2 = ")).expect("a v4l2 line");
    let issues = |src: &str| -> Vec<String> {
        Config::parse(src).expect("parses").validate().into_iter().map(|i| i.to_string()).collect()
    };
    let cases = [
        (text.replace(line, ""), "rig.cameras[0].v4l2: required for backend \"v4l2\""),
        (text.replace(line, "v4l2 = { buffers = 4 }"), "rig.cameras[0].v4l2.device: required"),
        (
            text.replace(line, "v4l2 = { device = \"/dev/video0\", width = 640, height = 480 }"),
            "rig.cameras[0].v4l2.width: the frame size 640x480 must match intrinsics (1280x720)",
        ),
        (
            text.replace("backend = \"v4l2\"", "backend = \"mock\""),
            "rig.cameras[0].v4l2: only for backend \"v4l2\"",
        ),
    ];
    for (src, want) in cases {
        let got = issues(&src);
        assert!(got.iter().any(|i| i.starts_with(want)), "{want:?} not in {got:?}");
    }
}
