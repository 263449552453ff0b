//! The synthetic town, written by the real binary and read back through gsreloc's readers:
//! the files, the conventions and the readers must agree.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use glam::DVec3;
use gsreloc::data::kitti360::{labels, Kitti360};
use gsreloc::data::manifest::Manifest;
use gsreloc::data::tum;
use gsreloc::geom::kitti360::cam0_to_world;
use gsreloc::geom::PinholeCamera;
use gsreloc_synth::dataset::{SynthConfig, Town, SEQUENCE};
use nalgebra::Vector2;

struct Generated {
    root: PathBuf,
    stdout: String,
    config: SynthConfig,
}

/// The small preset, written by the binary into a temporary folder; or, when
/// `GSRELOC_SYNTH_DEFAULT` names a folder that `gsreloc-synth --out` wrote with the default
/// preset, that dataset (to check the full-size town the same way).
fn generated() -> &'static Generated {
    static ONCE: OnceLock<Generated> = OnceLock::new();
    ONCE.get_or_init(|| {
        if let Some(root) = std::env::var_os("GSRELOC_SYNTH_DEFAULT") {
            let stdout = "time: (not run)\ndataset size: (not run)\n".to_string();
            return Generated {
                root: PathBuf::from(root),
                stdout,
                config: SynthConfig::default_preset(),
            };
        }
        // Cargo's scratch folder for integration tests, by a fixed name: the static is never
        // dropped, so a folder named by the process would be left behind by every run.
        let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("synth-test");
        let _ = std::fs::remove_dir_all(&root);
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_gsreloc-synth"))
            .args(["--preset", "small", "--out"])
            .arg(&root)
            .output()
            .expect("gsreloc-synth runs");
        assert!(
            out.status.success(),
            "gsreloc-synth failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Generated {
            root,
            stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
            config: SynthConfig::small_preset(),
        }
    })
}

fn open(root: &Path, drive: &str) -> Kitti360 {
    let manifest = Manifest::read(root).unwrap();
    Kitti360::open(root, &manifest.sequence, manifest.range(drive)).unwrap()
}

#[test]
fn the_generator_reports_its_time_and_size() {
    let g = generated();
    assert!(g.stdout.contains("time: "), "{}", g.stdout);
    assert!(g.stdout.contains("dataset size: "), "{}", g.stdout);
    let m = Manifest::read(&g.root).unwrap();
    assert_eq!(m.sequence, SEQUENCE);
    let c = &g.config;
    assert_eq!(open(&g.root, "map").frames.len(), c.map_frames as usize);
    assert_eq!(open(&g.root, "query").frames.len(), c.query_frames as usize);
    assert_eq!(
        open(&g.root, "query_opposite").frames.len(),
        c.opposite_frames as usize
    );
}

#[test]
fn lidar_points_land_on_the_surfaces_the_camera_sees() {
    let g = generated();
    let data = open(&g.root, "map");
    let town = Town::new(g.config.clone());
    let cam: PinholeCamera = data.camera();
    let velo_to_cam = data.calibration.velo_to_cam();
    let (mut checked, mut agree) = (0usize, 0usize);
    for frame in data.frames.iter().step_by(3) {
        let scan = data.load_scan(frame.index).unwrap();
        let labels_img = data
            .load_semantic(frame.index)
            .unwrap()
            .expect("semantic labels");
        let t_wc = frame.cam_to_world;
        let r = t_wc.0.rotation();
        let o = t_wc.centre();
        for p in scan.iter().step_by(7) {
            let p_cam = velo_to_cam.transform_point(&nalgebra::Vector3::new(
                p[0] as f64,
                p[1] as f64,
                p[2] as f64,
            ));
            if p_cam.z < 1.0 {
                continue;
            }
            let Some(uv) = cam.project(&p_cam) else {
                continue;
            };
            if !cam.contains(&uv) {
                continue;
            }
            let label = labels_img.get(uv.x as u32, uv.y as u32);
            if labels::is_movable(label) || label == labels::SKY {
                continue;
            }
            // Cast the camera ray through the point's projection, as the files say it lies.
            let ray_cam = cam.unproject(&Vector2::new(uv.x, uv.y), 1.0).normalize();
            let d = r * ray_cam;
            let dist =
                town.world
                    .ray_distance(DVec3::new(o.x, o.y, o.z), DVec3::new(d.x, d.y, d.z), &[]);
            checked += 1;
            if dist.is_some_and(|t| (t - p_cam.norm()).abs() <= 0.02) {
                agree += 1;
            }
        }
    }
    let fraction = agree as f64 / checked as f64;
    eprintln!(
        "{agree} of {checked} LiDAR points within 2 cm of the camera ray-cast depth ({:.2}%)",
        100.0 * fraction
    );
    assert!(checked > 2000, "only {checked} points checked");
    assert!(
        fraction >= 0.99,
        "{agree} of {checked} points ({:.2}%) within 2 cm",
        100.0 * fraction
    );
}

#[test]
fn cam0_to_world_file_equals_the_calibration_chain() {
    let g = generated();
    for drive in ["map", "query", "query_opposite"] {
        let data = open(&g.root, drive);
        for f in &data.frames {
            let chain = cam0_to_world(
                &f.imu_to_world,
                &data.calibration.cam_to_pose,
                &data.calibration.r_rect_00,
            );
            let diff = (chain.0.to_matrix() - f.cam_to_world.0.to_matrix())
                .abs()
                .max();
            assert!(
                diff <= 1e-9,
                "frame {}: cam0_to_world differs from the chain by {diff:e}",
                f.index
            );
        }
    }
}

#[test]
fn the_drives_overlap() {
    let g = generated();
    let map = open(&g.root, "map");
    let near = |drive: &str| {
        let q = open(&g.root, drive);
        let close = q
            .frames
            .iter()
            .filter(|f| {
                map.frames
                    .iter()
                    .any(|m| (m.cam_to_world.centre() - f.cam_to_world.centre()).norm() <= 5.0)
            })
            .count();
        close as f64 / q.frames.len() as f64
    };
    let revisit = near("query");
    eprintln!(
        "{:.1}% of the revisit frames have a map frame within 5 m",
        100.0 * revisit
    );
    assert!(
        revisit >= 0.9,
        "only {:.0}% of the revisit frames have a map frame within 5 m",
        100.0 * revisit
    );
    // The opposite stretch is two lanes away: near the map drive, though not within 5 m.
    let opposite = open(&g.root, "query_opposite");
    for f in &opposite.frames {
        let nearest = map
            .frames
            .iter()
            .map(|m| (m.cam_to_world.centre() - f.cam_to_world.centre()).norm())
            .fold(f64::MAX, f64::min);
        assert!(
            nearest < 12.0,
            "opposite frame {} is {nearest:.1} m from the map drive",
            f.index
        );
    }
}

#[test]
fn ground_truth_files_match_the_poses() {
    let g = generated();
    let m = Manifest::read(&g.root).unwrap();
    for (name, drive) in &m.drives {
        let gt = tum::read(&g.root.join(&drive.tum)).unwrap();
        let data = open(&g.root, name);
        assert_eq!(gt.len(), data.frames.len(), "{name}");
        for (s, f) in gt.iter().zip(&data.frames) {
            assert!(
                (s.timestamp - f.image_timestamp.unwrap()).abs() < 1e-6,
                "{name} frame {}",
                f.index
            );
            assert!(
                (s.pose.0.to_matrix() - f.cam_to_world.0.to_matrix())
                    .abs()
                    .max()
                    < 1e-9
            );
        }
    }
}

#[test]
fn movers_appear_only_in_the_query_drives_and_sky_is_labelled() {
    let g = generated();
    let count = |drive: &str, wanted: &[u8]| {
        let d = open(&g.root, drive);
        d.frames
            .iter()
            .map(|f| {
                d.load_semantic(f.index)
                    .unwrap()
                    .unwrap()
                    .data
                    .iter()
                    .filter(|l| wanted.contains(l))
                    .count()
            })
            .sum::<usize>()
    };
    let riders = [labels::RIDER, labels::BICYCLE];
    assert_eq!(
        count("map", &riders),
        0,
        "the map drive must not see the cyclists"
    );
    assert!(
        count("query", &riders) > 0,
        "the revisit should meet cyclists"
    );
    let map = open(&g.root, "map");
    let first = map.load_semantic(map.frames[0].index).unwrap().unwrap();
    let sky_top = (0..first.width)
        .filter(|&x| first.get(x, 0) == labels::SKY)
        .count();
    assert!(sky_top > 0, "some sky at the top of the first frame");
    let img = map.load_image(map.frames[0].index).unwrap();
    assert_eq!((img.width, img.height), map.calibration.image_size);
}

#[test]
fn rendering_is_deterministic() {
    let town = Town::new(SynthConfig::small_preset());
    let drive = &town.drives[1];
    let f = &drive.frames[3];
    let movers = town.movers(drive, f.time);
    let cam = town.rig.camera();
    let t = town.rig.cam0_to_world(&f.imu_to_world);
    let a =
        gsreloc_synth::render::render_camera(&town.world, &cam, &t, &drive.lighting, &movers, 5);
    let b =
        gsreloc_synth::render::render_camera(&town.world, &cam, &t, &drive.lighting, &movers, 5);
    assert_eq!(a, b);
    let other = Town::new(SynthConfig {
        seed: 8,
        ..SynthConfig::small_preset()
    });
    let c =
        gsreloc_synth::render::render_camera(&other.world, &cam, &t, &drive.lighting, &movers, 5);
    assert_ne!(a.0, c.0, "another seed builds another town");
}
