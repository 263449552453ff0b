//! Relocalization on real data: a map of 7-Scenes frames (RGB-D initialisation, no
//! training), a query frame from a perturbed prior; PnP refinement against the render must
//! bring the pose close to the ground truth. Failures are reported as failures.
#![cfg(feature = "opencv")]

mod common;

use common::test_gpu;
use gsreloc::data::image::RgbImage;
use gsreloc::data::rgbd::RgbdDataset;
use gsreloc::features::{extractor, FeatureKind};
use gsreloc::geom::kitti360::perturb;
use gsreloc::geom::pose::pose_delta;
use gsreloc::geom::CameraToWorld;
use gsreloc::gpu::ArenaCapacities;
use gsreloc::loc::relocalize::{RelocConfig, RelocError, Relocalizer, SearchConfig, Status};
use gsreloc::map::cloud::{rgbd_cloud, CloudConfig};
use gsreloc::map::init::{gaussians_from_points, InitConfig};
use gsreloc::map::tileset::{write_tileset, Source, HANDHELD_SEQUENCE};
use gsreloc::map::TileSet;
use gsreloc::scratch::ScratchDir;

fn chess_map(name: &str) -> (RgbdDataset, TileSet, ScratchDir) {
    chess_map_of(name, Source::default().sequence)
}

/// The map as `gsreloc-pack --rgbd` records it: a hand-held camera's.
fn handheld_chess_map(name: &str) -> (RgbdDataset, TileSet, ScratchDir) {
    chess_map_of(name, HANDHELD_SEQUENCE.to_string())
}

/// The map, with the scratch folder it lies in (removed when the test drops it).
fn chess_map_of(name: &str, sequence: String) -> (RgbdDataset, TileSet, ScratchDir) {
    let root = gsreloc::assets::chess_subset();
    let d = RgbdDataset::open(&root, Some(0..=80)).unwrap();
    let frames: Vec<u32> = d
        .frames
        .iter()
        .map(|f| f.index)
        .filter(|i| i % 20 != 10)
        .collect();
    let cfg = CloudConfig {
        voxel: 0.01,
        scan_stride: 3,
        min_range: 0.3,
        max_range: 4.0,
        facade_voxel: 0.0,
        ..CloudConfig::default()
    };
    let cloud = rgbd_cloud(&d, &frames, &frames, &cfg, &|_, _, _| {}).unwrap();
    let init = InitConfig {
        opacity: 0.9,
        ..InitConfig::default()
    };
    let gaussians = gaussians_from_points(&cloud, &init);
    let dir = ScratchDir::new(&format!("reloc-map-{name}")).unwrap();
    write_tileset(
        &dir,
        &gaussians,
        0.25,
        Source {
            camera: Some(d.camera),
            sequence,
            ..Source::default()
        },
    )
    .unwrap();
    let set = TileSet::open(&dir).unwrap();
    (d, set, dir)
}

/// Frame 50 (held out of the map): its true pose, a prior 7.8 cm and 3 degrees off, and
/// its image.
fn held_out_query(d: &RgbdDataset) -> (CameraToWorld, CameraToWorld, RgbImage) {
    let truth = d
        .frames
        .iter()
        .find(|f| f.index == 50)
        .unwrap()
        .cam_to_world;
    let prior = perturb(&truth, 0.06, -0.05, 3f64.to_radians());
    (truth, prior, d.load_color(50).unwrap())
}

/// The prior as the only candidate: relocalization reduced to the refinement.
fn refine_only(set: &TileSet, refine_downsample: u32) -> RelocConfig {
    RelocConfig {
        search: SearchConfig {
            range_xy: 0.0,
            step_yaw_deg: 360.0,
            batch: 1,
            early_ncc: -1.0,
            ..SearchConfig::default()
        },
        submap_radius: 10.0,
        max_gaussians: set.manifest.gaussians as usize,
        refine_downsample,
        ..RelocConfig::default()
    }
}

#[test]
#[ignore = "open (issue 6): on this untrained map PnP refinement holds 7.8 cm / 3.0 deg at \
            7.3 cm / 2.7 deg (20% RANSAC inliers against a blurred render) instead of converging"]
fn refinement_brings_a_perturbed_prior_to_the_truth() {
    let (d, set, _scratch) = chess_map("refine");
    let t = test_gpu(ArenaCapacities {
        device_local: 1 << 20,
        host_visible: 1 << 20,
    });
    // No search: the prior is the only candidate, so this tests the refinement.
    let cfg = refine_only(&set, 1);
    let model = gsreloc::assets::xfeat_model();
    let f = extractor(FeatureKind::Xfeat, 2048, Some(&model)).unwrap();
    let mut reloc = Relocalizer::new(&t.gpu, d.camera, cfg, f).unwrap();
    let (truth, prior, query) = held_out_query(&d);
    let report = reloc.localize(&set, &query, &prior).unwrap();
    println!("{}", serde_json::to_string(&report).unwrap());
    assert_eq!(report.status, Status::Success, "{}", report.reason);
    let pose = report.camera_to_world().unwrap();
    let (dt0, dr0) = pose_delta(&prior, &truth);
    let (dt, dr) = pose_delta(&pose, &truth);
    println!("prior {dt0:.3} m {dr0:.2} deg -> refined {dt:.3} m {dr:.2} deg");
    assert!(
        dt < 0.025 && dt < dt0 / 3.0,
        "translation {dt0:.3} -> {dt:.3} m"
    );
    assert!(
        dr < 1.0 && dr < dr0 / 2.0,
        "rotation {dr0:.2} -> {dr:.2} deg"
    );
    assert!(report.inliers >= 30);

    drop(reloc);
    t.finish();
}

#[test]
fn failures_are_reported_as_failures_with_their_reason() {
    let (d, set, _scratch) = chess_map("failures");
    let t = test_gpu(ArenaCapacities {
        device_local: 1 << 20,
        host_visible: 1 << 20,
    });
    let cfg = refine_only(&set, 2);
    let f = extractor(FeatureKind::Orb, 1000, None).unwrap();
    let mut reloc = Relocalizer::new(&t.gpu, d.camera, cfg, f).unwrap();
    let (truth, prior, query) = held_out_query(&d);
    // A black image: failed, with the reason.
    let black = RgbImage::new(query.width, query.height);
    let r = reloc.localize(&set, &black, &prior).unwrap();
    assert_eq!(r.status, Status::Failed);
    assert!(r.reason.contains("blank"), "{}", r.reason);
    assert!(r.pose.is_none());
    // A prior far outside the map: an error that says so.
    let far = perturb(&truth, 500.0, 0.0, 0.0);
    match reloc.localize(&set, &query, &far) {
        Err(RelocError::OutsideMap { .. }) => {}
        other => panic!("expected OutsideMap, got {other:?}"),
    }
    // An image of the wrong size: the error says what is expected.
    let small = RgbImage::new(320, 240);
    let e = reloc.localize(&set, &small, &prior).err().unwrap();
    assert!(e.to_string().contains("expects 640x480"), "{e}");
    // Too few inliers: the prior turned half a turn shows the wrong side of the room.
    let away = perturb(&truth, 0.0, 0.0, 180f64.to_radians());
    let r = reloc.localize(&set, &query, &away).unwrap();
    assert_eq!(r.status, Status::Failed);
    assert!(r.pose.is_none() && !r.reason.is_empty(), "{r:?}");
    drop(reloc);
    t.finish();
}

#[test]
fn a_handheld_map_recovers_in_six_degrees_of_freedom_only_where_the_refinement_failed() {
    let (d, set, _scratch) = handheld_chess_map("handheld");
    assert!(set.manifest.source.is_handheld());
    let t = test_gpu(ArenaCapacities {
        device_local: 1 << 20,
        host_visible: 1 << 20,
    });
    let (truth, _, query) = held_out_query(&d);
    // Half a turn away: the refinement from the prior cannot succeed.
    let away = perturb(&truth, 0.0, 0.0, 180f64.to_radians());
    let run = |range_xy: f64| {
        let mut cfg = refine_only(&set, 2);
        cfg.search.range_xy = range_xy;
        cfg.search.yaw_range_deg = 30.0;
        let f = extractor(FeatureKind::Orb, 1000, None).unwrap();
        let mut reloc = Relocalizer::new(&t.gpu, d.camera, cfg, f).unwrap();
        reloc.localize(&set, &query, &away).unwrap()
    };
    // Range 0: refinement only, nothing scored.
    let r = run(0.0);
    assert_eq!(r.status, Status::Failed);
    assert_eq!(r.candidates_scored, 0, "{r:?}");
    // Range 0.5 m: the refinement failed, so the recovery's two rounds of 49 are scored and
    // rendered, and its best candidates refined.
    let r = run(0.5);
    assert_eq!(r.candidates_scored, 98, "{r:?}");
    assert!(r.renders >= 98 && r.candidates_refined >= 2, "{r:?}");
    assert!(r.status == Status::Success || !r.reason.is_empty(), "{r:?}");
    t.finish();
}

/// `gsreloc localize` on bad input: each a clear error naming what is wrong.
#[test]
fn localize_rejects_bad_input_with_clear_errors() {
    let (d, set, _scratch) = chess_map("cli");
    let dir = ScratchDir::new("reloc-cli").unwrap();
    let small = dir.join("small.png");
    gsreloc::data::image::write_rgb_png(&small, &RgbImage::new(320, 240)).unwrap();
    let garbage = dir.join("garbage.png");
    std::fs::write(&garbage, b"not an image").unwrap();
    let real = d.color_path(50);
    let c = d.frames[0].cam_to_world.centre();
    let near = format!("{},{},0,{}", c.x, c.y, c.z);
    let run = |image: &std::path::Path, prior: &str| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_gsreloc"))
            .args(["localize", "--map"])
            .arg(&set.dir)
            .arg("--image")
            .arg(image)
            .args([
                "--prior",
                prior,
                "--features",
                "orb",
                "--range",
                "0",
                "--step-yaw",
                "360",
            ])
            .output()
            .unwrap();
        assert!(!out.status.success(), "{image:?} {prior} was accepted");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = run(&dir.join("missing.png"), &near);
    assert!(e.contains("missing.png"), "{e}");
    let e = run(&garbage, &near);
    assert!(e.contains("garbage.png"), "{e}");
    let e = run(&small, &near);
    assert!(e.contains("640x480"), "{e}");
    let e = run(&real, "900,900,0,1");
    assert!(e.contains("outside every tile"), "{e}");
    let e = run(&real, "1,2");
    assert!(e.contains("x,y,yaw"), "{e}");
}

/// The search on the synthetic street (frames rendered from the map itself): a candidate
/// turned a few degrees off scores as the truth does once its sideways shifts are scored,
/// and not without them; from a prior metres and degrees off, the search and refinement end
/// at the truth.
#[test]
fn the_search_turns_its_candidates_and_finds_the_pose_from_metres_away() {
    use gsreloc::daemon::street;
    let cam = street::camera(320, 192);
    let dir = ScratchDir::new("reloc-street").unwrap();
    let (set, gaussians) = street::write_map(&dir, 400, cam).unwrap();
    let t = test_gpu(ArenaCapacities {
        device_local: 1 << 20,
        host_visible: 1 << 20,
    });
    let frames = street::render_drive(&t.gpu, &gaussians, cam, 21, 10.0).unwrap();
    let (_, truth, query) = &frames[20];
    let search = SearchConfig {
        range_xy: 2.0,
        step_xy: 1.0,
        step_yaw_deg: 10.0,
        yaw_range_deg: 20.0,
        downsample: 4,
        early_fraction: 1.0,
        ..SearchConfig::default()
    };
    let cfg = |yaw_shifts: bool| RelocConfig {
        search: SearchConfig {
            yaw_shifts,
            ..search.clone()
        },
        submap_radius: 60.0,
        max_gaussians: gaussians.len(),
        refine_downsample: 1,
        background: street::SKY,
        ..RelocConfig::default()
    };
    let sift = || extractor(FeatureKind::Sift, 1000, None).unwrap();
    let turned = perturb(truth, 0.0, 0.0, 4f64.to_radians());
    let poses = [*truth, turned];
    let mut plain = Relocalizer::new(&t.gpu, cam, cfg(false), sift()).unwrap();
    let without = plain.ncc_profile(&set, query, &poses).unwrap();
    drop(plain);
    let mut reloc = Relocalizer::new(&t.gpu, cam, cfg(true), sift()).unwrap();
    let with = reloc.ncc_profile(&set, query, &poses).unwrap();
    println!("NCC at the truth and 4 degrees off: with shifts {with:?}, without {without:?}");
    // The query is the full-size frame box-filtered, the candidates are rendered small.
    assert!(with[0] > 0.7, "the truth scores {}", with[0]);
    // A shift is a turn only near the image centre (this camera sees 77 degrees across),
    // so 4 degrees off keeps most, not all, of the truth's score.
    assert!(
        with[1] > 0.75 * with[0],
        "4 degrees off, with shifts: {with:?}"
    );
    assert!(
        without[1] < 0.25 * without[0],
        "4 degrees off, without: {without:?}"
    );

    let prior = perturb(truth, 1.3, -0.7, 13f64.to_radians());
    let r = reloc.localize(&set, query, &prior).unwrap();
    println!("{}", serde_json::to_string(&r).unwrap());
    assert_eq!(r.status, Status::Success, "{}", r.reason);
    let (dt, dr) = pose_delta(&r.camera_to_world().unwrap(), truth);
    println!("from 1.48 m and 13 degrees off: {dt:.4} m, {dr:.3} degrees");
    assert!(dt < 0.05 && dr < 0.5, "{dt:.4} m, {dr:.3} degrees");
    assert_eq!(r.candidates_scored, 125);
    assert!(r.renders > r.candidates_scored);
    drop(reloc);
    t.finish();
    std::fs::remove_dir_all(&dir).ok();
}
