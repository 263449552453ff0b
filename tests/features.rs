//! Features on real 7-Scenes frames: each extractor finds keypoints whose mutual matches
//! agree with the ground-truth geometry (depth and poses), and the GPU matcher equals the CPU
//! reference.
#![cfg(all(feature = "opencv", feature = "onnx"))]

mod common;

use std::path::PathBuf;

use common::test_gpu;
use gsreloc::data::rgbd::RgbdDataset;
use gsreloc::features::matching::{match_mutual_cpu, GpuMatcher};
use gsreloc::features::{extractor, FeatureKind, Features};
use gsreloc::gpu::ArenaCapacities;
use nalgebra::Vector2;

fn chess() -> RgbdDataset {
    let root = gsreloc::assets::chess_subset();
    RgbdDataset::open(&root, Some(0..=20)).unwrap()
}

fn model() -> PathBuf {
    gsreloc::assets::xfeat_model()
}

/// Frames 0 and 10 of the chess subset, grey: the pair every test here matches.
fn frames_0_and_10(
    d: &RgbdDataset,
) -> (
    gsreloc::data::image::GrayImage,
    gsreloc::data::image::GrayImage,
) {
    (
        d.load_color(0).unwrap().to_gray(),
        d.load_color(10).unwrap().to_gray(),
    )
}

/// Share of matches whose frame-0 keypoint, lifted with frame 0's depth and moved by the
/// ground-truth poses, lands within 4 px of its frame-10 keypoint.
fn geometric_agreement(
    d: &RgbdDataset,
    a: &Features,
    b: &Features,
    m: &[gsreloc::features::matching::Match],
) -> f64 {
    let depth = d.load_depth(0).unwrap();
    let pose = |i: u32| d.frames.iter().find(|f| f.index == i).unwrap().cam_to_world;
    let (p0, p1) = (pose(0), pose(10));
    let (mut good, mut judged) = (0, 0);
    for x in m {
        let k = a.keypoints[x.a as usize];
        let (u, v) = (k.x as u32, k.y as u32);
        let z = depth.data[(v * depth.width + u) as usize];
        if z <= 0.0 {
            continue;
        }
        let pc = d
            .camera
            .unproject(&Vector2::new(k.x as f64, k.y as f64), z as f64);
        let pw = p0.camera_to_world_point(&pc);
        let Some(uv) = d.camera.project(&p1.inverse().world_to_camera_point(&pw)) else {
            continue;
        };
        let kb = b.keypoints[x.b as usize];
        judged += 1;
        if (uv.x - kb.x as f64).hypot(uv.y - kb.y as f64) < 4.0 {
            good += 1;
        }
    }
    assert!(judged > 20, "only {judged} matches with depth");
    good as f64 / judged as f64
}

/// More than 80 matches between frames 0 and 10, and over 60% of them within 4 px of where
/// the ground truth's depth and poses put them.
fn assert_agrees_with_the_truth(
    what: &str,
    d: &RgbdDataset,
    a: &Features,
    b: &Features,
    m: &[gsreloc::features::matching::Match],
) {
    let share = geometric_agreement(d, a, b, m);
    println!(
        "{what}: {} matches, {:.0}% within 4 px of the truth",
        m.len(),
        100.0 * share
    );
    assert!(m.len() > 80, "{what}: {} matches", m.len());
    assert!(
        share > 0.6,
        "{what}: {share:.2} of matches agree with the ground truth"
    );
}

#[test]
fn every_extractor_matches_real_frames_consistently_with_the_ground_truth() {
    let d = chess();
    let (i0, i1) = frames_0_and_10(&d);
    let t = test_gpu(ArenaCapacities {
        device_local: 16 << 20,
        host_visible: 16 << 20,
    });
    let mut gpu = GpuMatcher::new(&t.gpu, &t.arena, 2048, 256).unwrap();
    for kind in [FeatureKind::Sift, FeatureKind::Orb, FeatureKind::Xfeat] {
        let mut f = extractor(kind, 1024, Some(&model())).unwrap();
        let (a, b) = (f.extract(&i0).unwrap(), f.extract(&i1).unwrap());
        assert!(
            a.len() > 300 && b.len() > 300,
            "{kind:?}: {} and {} keypoints",
            a.len(),
            b.len()
        );
        assert!(a.len() <= 1024);
        let m = match_mutual_cpu(&a, &b, f.min_similarity());
        assert_agrees_with_the_truth(&format!("{kind:?}"), &d, &a, &b, &m);
        let g = gpu.match_mutual(&a, &b, f.min_similarity()).unwrap();
        assert_eq!(g.len(), m.len(), "{kind:?}");
        for (x, y) in g.iter().zip(&m) {
            assert_eq!((x.a, x.b), (y.a, y.b), "{kind:?}");
            assert!((x.similarity - y.similarity).abs() < 1e-4);
        }
    }
    drop(gpu);
    t.finish();
}

#[test]
fn xfeat_without_a_model_is_a_clear_error() {
    let err = extractor(FeatureKind::Xfeat, 1024, None)
        .err()
        .expect("no model");
    assert!(err.to_string().contains("xfeat_backbone.onnx"), "{err}");
    let err = extractor(
        FeatureKind::Xfeat,
        1024,
        Some(&PathBuf::from("/nonexistent/x.onnx")),
    )
    .err()
    .expect("missing model");
    assert!(err.to_string().contains("/nonexistent/x.onnx"), "{err}");
    let err = "surf".parse::<FeatureKind>().err().unwrap();
    assert!(err.to_string().contains("sift, orb or xfeat"), "{err}");
}

#[test]
fn lighterglue_matches_real_frames_consistently_with_the_ground_truth() {
    use gsreloc::features::lighterglue::{LighterGlue, MIN_SCORE};
    let d = chess();
    let (i0, i1) = frames_0_and_10(&d);
    let mut f = extractor(FeatureKind::Xfeat, 1024, Some(&model())).unwrap();
    let (a, b) = (f.extract(&i0).unwrap(), f.extract(&i1).unwrap());
    let mut glue = LighterGlue::load(&gsreloc::assets::lighterglue_model()).unwrap();
    let size = (i0.width, i0.height);
    let m = glue.match_pairs(&a, size, &b, size).unwrap();
    assert_agrees_with_the_truth("LighterGlue", &d, &a, &b, &m);
    assert!(m.iter().all(|x| x.similarity > MIN_SCORE));
    // One keypoint at most once on each side.
    for side in [0, 1] {
        let mut seen: Vec<u32> = m.iter().map(|x| [x.a, x.b][side]).collect();
        seen.sort_unstable();
        seen.dedup();
        assert_eq!(seen.len(), m.len(), "side {side}");
    }
    // SIFT's 128-float descriptors are refused by name, not fed to the model.
    let mut sift = extractor(FeatureKind::Sift, 256, None).unwrap();
    let s = sift.extract(&i0).unwrap();
    let err = glue.match_pairs(&s, size, &s, size).unwrap_err();
    assert!(err.to_string().contains("XFeat's 64"), "{err}");
}
