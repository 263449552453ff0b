//! The CPU reference renderer: finite-difference checks of its backward pass for every
//! parameter kind and for the pose, and invariants of its forward pass.

use gsreloc::geom::{PinholeCamera, Se3, WorldToCamera};
use gsreloc::scratch::ScratchDir;
use gsreloc::splat::cpu::{backward_params, render, render_params};
use gsreloc::splat::{random_scene, Gaussian};
use nalgebra::Vector6;
use rand::{Rng, SeedableRng};

fn camera() -> PinholeCamera {
    PinholeCamera {
        fx: 60.0,
        fy: 58.0,
        cx: 32.3,
        cy: 23.8,
        width: 64,
        height: 48,
    }
}

fn pose() -> WorldToCamera {
    WorldToCamera(Se3::exp(&Vector6::new(
        0.05, -0.03, 0.1, 0.02, -0.03, 0.015,
    )))
}

struct Loss {
    colour: Vec<[f64; 3]>,
    depth: Vec<f64>,
    alpha: Vec<f64>,
}

fn random_loss(n: usize, seed: u64) -> Loss {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    Loss {
        colour: (0..n)
            .map(|_| [0; 3].map(|_: i32| rng.random_range(-1.0..1.0)))
            .collect(),
        depth: (0..n).map(|_| rng.random_range(-0.2..0.2)).collect(),
        alpha: (0..n).map(|_| rng.random_range(-1.0..1.0)).collect(),
    }
}

fn loss_value(params: &[[f64; 14]], cam: &PinholeCamera, pose: &WorldToCamera, w: &Loss) -> f64 {
    let r = render_params(params, cam, pose);
    let mut l = 0.0;
    for k in 0..r.colour.len() {
        for c in 0..3 {
            l += w.colour[k][c] * r.colour[k][c];
        }
        l += w.depth[k] * r.depth[k] + w.alpha[k] * r.alpha[k];
    }
    l
}

fn relative_error(a: f64, n: f64, floor: f64) -> f64 {
    (a - n).abs() / a.abs().max(n.abs()).max(floor)
}

/// Central difference of `f` at step `h`, retried at `h / 10` when it disagrees with
/// `analytic`: the 1/255 alpha cut makes the loss jump where a pixel centre crosses a
/// Gaussian's cut-off ellipse, and a step that straddles such a jump says nothing about the
/// derivative. A real error in the backward pass fails at both steps.
fn checked_difference(analytic: f64, floor: f64, f: impl Fn(f64) -> f64) -> (f64, f64) {
    let mut best = (f64::NAN, f64::INFINITY);
    for h in [1e-6, 1e-7] {
        let numeric = (f(h) - f(-h)) / (2.0 * h);
        let err = relative_error(analytic, numeric, floor);
        if err < best.1 {
            best = (numeric, err);
        }
        if err <= 1e-3 {
            break;
        }
    }
    best
}

#[test]
fn backward_matches_finite_differences_for_every_parameter_kind_and_the_pose() {
    let cam = camera();
    let pose = pose();
    // Seed 4 spreads Gaussians past 1.3 half fields of view, where the Jacobian is clamped.
    for (seed, spread) in [(1u64, 0.45f32), (2, 0.45), (3, 0.45), (4, 1.1)] {
        let scene = random_scene(40, (2.0, 6.0), spread, seed);
        let params: Vec<[f64; 14]> = scene.iter().map(Gaussian::to_params).collect();
        let w = random_loss((cam.width * cam.height) as usize, seed + 100);
        let grads = backward_params(&params, &cam, &pose, &w.colour, &w.depth, &w.alpha);
        let kinds: [(&str, std::ops::Range<usize>); 5] = [
            ("mean", 0..3),
            ("log_scale", 3..6),
            ("rotation", 6..10),
            ("colour", 10..13),
            ("opacity", 13..14),
        ];
        for (name, range) in kinds {
            let scale = grads
                .gaussians
                .iter()
                .flat_map(|g| g[range.clone()].iter())
                .fold(0.0f64, |m, v| m.max(v.abs()));
            let (mut worst, mut checked) = (0.0f64, 0);
            for (i, g) in grads.gaussians.iter().enumerate() {
                for p in range.clone() {
                    let (_, err) = checked_difference(g[p], 1e-4 * scale, |h| {
                        let mut moved = params.clone();
                        moved[i][p] += h;
                        loss_value(&moved, &cam, &pose, &w)
                    });
                    worst = worst.max(err);
                    checked += 1;
                }
            }
            assert!(scale > 0.0, "{name}: all gradients are zero");
            assert!(
                worst <= 1e-3,
                "seed {seed}, {name}: worst relative error {worst:.2e} over {checked} gradients"
            );
            eprintln!(
                "seed {seed}, {name}: worst relative error {worst:.2e} over {checked} gradients"
            );
        }
        let scale = grads.pose.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for k in 0..6 {
            let (numeric, err) = checked_difference(grads.pose[k], 1e-4 * scale, |h| {
                let mut e = Vector6::zeros();
                e[k] = h;
                loss_value(
                    &params,
                    &cam,
                    &WorldToCamera(Se3::exp(&e).compose(&pose.0)),
                    &w,
                )
            });
            assert!(err <= 1e-3, "seed {seed}, pose component {k}: analytic {} numeric {numeric} (relative error {err:.2e})", grads.pose[k]);
        }
    }
}

#[test]
fn culled_gaussians_change_nothing_and_rendering_is_deterministic() {
    let cam = camera();
    let pose = pose();
    let scene = random_scene(50, (2.0, 6.0), 0.45, 9);
    let a = render(&scene, &cam, &pose);
    let mut more = scene.clone();
    // Behind the camera, and far off to the side: both culled.
    more.push(Gaussian {
        mean: [0.0, 0.0, -3.0],
        ..scene[0]
    });
    more.push(Gaussian {
        mean: [500.0, 0.0, 3.0],
        ..scene[0]
    });
    let b = render(&more, &cam, &pose);
    assert_eq!(a.colour, b.colour);
    assert_eq!(a.depth, b.depth);
    let c = render(&scene, &cam, &pose);
    assert_eq!(a.alpha, c.alpha);
    // Alpha is a coverage in [0, 1]; depth lies within the scene's depth range where covered.
    for k in 0..a.alpha.len() {
        assert!((0.0..=1.0).contains(&a.alpha[k]));
        if a.alpha[k] > 0.5 {
            let z = a.depth[k] / a.alpha[k];
            assert!((1.5..7.0).contains(&z), "pixel {k}: depth {z}");
        }
    }
    assert!(
        a.alpha.iter().filter(|&&v| v > 0.5).count() > 200,
        "the scene covers the image"
    );
}

#[test]
fn an_opaque_gaussian_in_front_hides_what_is_behind() {
    let cam = camera();
    let pose = WorldToCamera(Se3::identity());
    let back = Gaussian {
        mean: [0.0, 0.0, 5.0],
        log_scale: [0.0; 3],
        rotation: [1.0, 0.0, 0.0, 0.0],
        colour: [0.0, 0.0, 1.0],
        opacity_logit: 8.0,
    };
    let front = Gaussian {
        mean: [0.0, 0.0, 2.0],
        colour: [1.0, 0.0, 0.0],
        ..back
    };
    let r = render(&[back, front], &cam, &pose);
    let centre = (24 * 64 + 32) as usize;
    assert!(
        r.colour[centre][0] > 0.98 && r.colour[centre][2] < 0.02,
        "{:?}",
        r.colour[centre]
    );
    assert!((r.depth[centre] - 2.0).abs() < 0.05, "{}", r.depth[centre]);
}

#[test]
fn ply_round_trips_and_bad_files_are_errors() {
    use gsreloc::splat::ply::{read_ply, write_ply};
    let dir = ScratchDir::new("ply").unwrap();
    let scene = random_scene(100, (2.0, 6.0), 0.45, 4);
    let path = dir.join("scene.ply");
    write_ply(&path, &scene).unwrap();
    let back = read_ply(&path).unwrap();
    assert_eq!(back.len(), scene.len());
    for (a, b) in scene.iter().zip(&back) {
        assert_eq!(a.mean, b.mean);
        assert_eq!(a.rotation, b.rotation);
        assert_eq!(a.log_scale, b.log_scale);
        assert_eq!(a.opacity_logit, b.opacity_logit);
        for c in 0..3 {
            assert!(
                (a.colour[c] - b.colour[c]).abs() < 1e-6,
                "colour through SH band 0"
            );
        }
    }
    let bytes = std::fs::read(&path).unwrap();
    let header_end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap()
        + 11;
    assert!(std::str::from_utf8(&bytes[..header_end])
        .unwrap()
        .contains("property float f_dc_0\n"));
    std::fs::write(&path, &bytes[..bytes.len() - 10]).unwrap();
    let err = read_ply(&path).unwrap_err().to_string();
    assert!(
        err.contains("scene.ply") && err.contains("fewer than the 100 vertices"),
        "{err}"
    );
    std::fs::write(&path, b"ply\nformat ascii 1.0\nend_header\n").unwrap();
    let err = read_ply(&path).unwrap_err().to_string();
    assert!(err.contains("binary_little_endian"), "{err}");
    let err = read_ply(&dir.join("missing.ply")).unwrap_err().to_string();
    assert!(err.contains("missing.ply"), "{err}");
}

#[test]
fn ply_colours_clamp_at_zero_as_in_3dgs_and_a_huge_count_is_refused() {
    use gsreloc::splat::ply::{read_ply, write_ply};
    let dir = ScratchDir::new("ply-neg").unwrap();
    let mut scene = random_scene(50, (2.0, 6.0), 0.45, 8);
    for (i, g) in scene.iter_mut().enumerate() {
        g.colour = [-0.4, 0.3, if i % 2 == 0 { -0.05 } else { 1.2 }];
    }
    let path = dir.join("negative.ply");
    write_ply(&path, &scene).unwrap();
    let back = read_ply(&path).unwrap();
    for (i, g) in back.iter().enumerate() {
        assert_eq!(g.colour[0], 0.0, "a negative colour clamps at 0");
        assert!((g.colour[1] - 0.3).abs() < 1e-6);
        let want = if i % 2 == 0 { 0.0 } else { 1.2 };
        assert!((g.colour[2] - want).abs() < 1e-6, "{:?}", g.colour);
    }
    // The CPU reference renders the clamped scene with no negative colour anywhere.
    let r = render(&back, &camera(), &pose());
    assert!(r.colour.iter().flatten().all(|&c| c >= 0.0));
    let bytes = std::fs::read(&path).unwrap();
    let text = String::from_utf8_lossy(&bytes[..200]).to_string();
    let huge = text.replacen("element vertex 50", "element vertex 4000000000", 1);
    let mut forged = huge.into_bytes();
    forged.extend_from_slice(&bytes[200..]);
    std::fs::write(&path, &forged).unwrap();
    let err = read_ply(&path).unwrap_err().to_string();
    assert!(err.contains("4000000000 vertices"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_render_command_writes_colour_depth_and_alpha() {
    let dir = ScratchDir::new("render-cli").unwrap();
    let ply = dir.join("scene.ply");
    gsreloc::splat::ply::write_ply(&ply, &random_scene(200, (2.0, 6.0), 0.45, 5)).unwrap();
    let out = dir.join("view.png");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_gsreloc"))
        .args([
            "render",
            "--cpu",
            "--intrinsics",
            "60,58,32,24,64,48",
            "--pose",
            "0,0,0,0,0,0,1",
            "--ply",
        ])
        .arg(&ply)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let colour = gsreloc::data::image::read_rgb(&out, Some((64, 48))).unwrap();
    assert!(colour.data.iter().any(|&v| v > 30), "something is drawn");
    let depth = image::open(dir.join("view_depth.png"))
        .unwrap()
        .into_luma16();
    let mm: Vec<u16> = depth.as_raw().iter().copied().filter(|&d| d > 0).collect();
    assert!(
        !mm.is_empty() && mm.iter().all(|&d| (1500..7000).contains(&d)),
        "depths in mm within the scene"
    );
    assert!(dir.join("view_alpha.png").is_file());
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_gsreloc"))
        .args([
            "render", "--cpu", "--pose", "1,2,3", "--out", "x.png", "--ply",
        ])
        .arg(&ply)
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected 7 comma-separated numbers"));
}
