//! The GPU splatting kernels against the CPU reference, on lavapipe.

mod common;

use common::{test_gpu, TestGpu};
use gsreloc::geom::{PinholeCamera, Se3, WorldToCamera};
use gsreloc::gpu::ArenaCapacities;
use gsreloc::splat::cpu;
use gsreloc::splat::gpu::{GpuSplatter, SplatCapacities};
use gsreloc::splat::{random_scene, Gaussian};
use nalgebra::Vector6;
use rand::{Rng, SeedableRng};

fn camera(width: u32, height: u32) -> PinholeCamera {
    PinholeCamera {
        fx: width as f64 * 0.95,
        fy: width as f64 * 0.93,
        cx: width as f64 * 0.5 + 0.3,
        cy: height as f64 * 0.5 - 0.2,
        width,
        height,
    }
}

fn poses(n: usize) -> Vec<WorldToCamera> {
    (0..n)
        .map(|i| {
            WorldToCamera(Se3::exp(&Vector6::new(
                0.05 * i as f64,
                -0.03,
                0.1,
                0.02,
                -0.03 + 0.02 * i as f64,
                0.015,
            )))
        })
        .collect()
}

fn arena() -> ArenaCapacities {
    ArenaCapacities {
        device_local: 96 << 20,
        host_visible: 32 << 20,
    }
}

/// A renderer of `views` views of `cam`'s size with `scene` uploaded.
fn splatter_of(t: &TestGpu, scene: &[Gaussian], cam: &PinholeCamera, views: u32) -> GpuSplatter {
    let caps = SplatCapacities {
        max_gaussians: scene.len() as u32,
        max_views: views,
        width: cam.width,
        height: cam.height,
        max_intersections: 200_000,
    };
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    splat.upload_gaussians(scene).unwrap();
    splat
}

fn assert_forward_matches(scene: &[Gaussian], cam: &PinholeCamera, views: usize) {
    let t = test_gpu(arena());
    let mut splat = splatter_of(&t, scene, cam, views as u32);
    let poses = poses(views);
    let stats = splat.render(cam, &poses).unwrap();
    assert_eq!(stats.dropped, 0);
    assert!(stats.intersections > 0);
    for (v, pose) in poses.iter().enumerate() {
        let gpu = splat.read_view(v as u32).unwrap();
        let cpu = cpu::render(scene, cam, pose);
        let (mut colour_err, mut depth_err) = (0.0f64, 0.0f64);
        for k in 0..cpu.colour.len() {
            for c in 0..3 {
                colour_err = colour_err.max((gpu.colour[k][c] as f64 - cpu.colour[k][c]).abs());
            }
            colour_err = colour_err.max((gpu.alpha[k] as f64 - cpu.alpha[k]).abs());
            depth_err = depth_err
                .max((gpu.depth[k] as f64 - cpu.depth[k]).abs() / cpu.depth[k].abs().max(1.0));
        }
        assert!(
            colour_err <= 2e-3,
            "view {v}: colour/alpha differs by {colour_err:.2e}"
        );
        assert!(
            depth_err <= 1e-3,
            "view {v}: depth differs by {depth_err:.2e} (relative)"
        );
        assert!(
            cpu.alpha.iter().filter(|&&a| a > 0.3).count() > cpu.alpha.len() / 4,
            "the scene should cover the image"
        );
    }
    drop(splat);
    t.finish();
}

/// Six blocks of 256 Gaussians: two ahead of a camera at the origin, two behind it, and two
/// in a tight cluster beside its view (x / z = -0.75, the view's edge -0.53) of small
/// Gaussians, but the second holds one 0.5 m across, which reaches in.
fn blocks_around_the_camera() -> Vec<Gaussian> {
    let ahead = random_scene(512, (2.0, 6.0), 0.45, 5);
    let behind = ahead.iter().map(|g| Gaussian {
        mean: [g.mean[0], g.mean[1], -g.mean[2]],
        ..*g
    });
    let beside = ahead.iter().enumerate().map(|(i, g)| Gaussian {
        mean: [
            -3.0 + 0.01 * g.mean[0],
            0.01 * g.mean[1],
            4.0 + 0.01 * g.mean[2],
        ],
        log_scale: if i == 256 { [-0.7; 3] } else { [-4.0; 3] },
        opacity_logit: if i == 256 { 3.0 } else { g.opacity_logit },
        ..*g
    });
    ahead.iter().copied().chain(behind).chain(beside).collect()
}

/// The largest colour difference between view `v` of the last render and the CPU reference.
fn worst_colour(
    splat: &mut GpuSplatter,
    v: u32,
    scene: &[Gaussian],
    cam: &PinholeCamera,
    pose: &WorldToCamera,
) -> f64 {
    let gpu = splat.read_view(v).unwrap();
    let cpu = cpu::render(scene, cam, pose);
    (0..cpu.colour.len())
        .flat_map(|k| (0..3).map(move |c| (k, c)))
        .map(|(k, c)| (gpu.colour[k][c] as f64 - cpu.colour[k][c]).abs())
        .fold(0.0, f64::max)
}

/// The projection skips the blocks that cannot reach the image (`splat::blocks`), and the
/// image is the CPU reference's, which projects them all.
#[test]
fn blocks_out_of_view_are_skipped_and_the_image_is_unchanged() {
    let cam = camera(64, 48);
    let scene = blocks_around_the_camera();
    let t = test_gpu(arena());
    let mut splat = splatter_of(&t, &scene, &cam, 2);
    let near = WorldToCamera(Se3::identity());
    let stats = splat.render(&cam, &[near]).unwrap();
    assert_eq!(stats.blocks, 6);
    // Ahead (2) and the beside block that reaches in; not behind (2) or the other.
    assert_eq!(stats.projected_blocks, 3);
    let worst = worst_colour(&mut splat, 0, &scene, &cam, &near);
    assert!(worst <= 2e-3, "colour differs by {worst:.2e}");
    // 20 m back the camera sees every block. Rendered in the second view first, then beside
    // the near view in one batch: the near view's skipped slots must not keep the counts
    // the far view's render left there.
    let far = WorldToCamera(Se3::from_rt(
        nalgebra::Matrix3::identity(),
        nalgebra::Vector3::new(0.0, 0.0, 20.0),
    ));
    let stats = splat.render(&cam, &[far, far]).unwrap();
    assert_eq!(stats.projected_blocks, 12);
    let stats = splat.render(&cam, &[far, near]).unwrap();
    assert_eq!(stats.projected_blocks, 6 + 3);
    for (v, pose) in [(0, &far), (1, &near)] {
        let worst = worst_colour(&mut splat, v, &scene, &cam, pose);
        assert!(worst <= 2e-3, "view {v}: colour differs by {worst:.2e}");
    }
    drop(splat);
    t.finish();
}

#[test]
fn gpu_forward_equals_cpu_forward() {
    let cam = camera(64, 48);
    assert_forward_matches(&random_scene(300, (2.0, 6.0), 0.45, 1), &cam, 1);
}

/// The smallest Gaussians a projection makes (their footprint the dilation alone: the
/// largest conic there is) and thin streaks at every angle, at every offset within a tile:
/// the forward pass chains each falloff down a tile's column from two exps
/// (splat_falloff.glsl), where the CPU reference takes an exp per pixel.
#[test]
fn the_smallest_and_thinnest_gaussians_render_as_the_reference_does() {
    let cam = camera(64, 48);
    let scene: Vec<Gaussian> = random_scene(600, (2.0, 6.0), 0.45, 7)
        .iter()
        .enumerate()
        .map(|(i, g)| Gaussian {
            log_scale: if i % 2 == 0 {
                [-9.0; 3]
            } else {
                [-0.8, -9.0, -9.0]
            },
            opacity_logit: 5.0,
            ..*g
        })
        .collect();
    let t = test_gpu(arena());
    let mut splat = splatter_of(&t, &scene, &cam, 1);
    let pose = poses(1)[0];
    let stats = splat.render(&cam, &[pose]).unwrap();
    assert_eq!(stats.dropped, 0);
    let cpu = cpu::render(&scene, &cam, &pose);
    let drawn = cpu.alpha.iter().filter(|&&a| a > 0.1).count();
    assert!(drawn > cpu.alpha.len() / 10, "{drawn} pixels drawn");
    let colour = worst_colour(&mut splat, 0, &scene, &cam, &pose);
    let gpu = splat.read_view(0).unwrap();
    let alpha = (0..cpu.alpha.len())
        .map(|k| (gpu.alpha[k] as f64 - cpu.alpha[k]).abs())
        .fold(0.0, f64::max);
    assert!(
        colour <= 2e-3 && alpha <= 2e-3,
        "colour {colour:.2e}, alpha {alpha:.2e}"
    );
    drop(splat);
    t.finish();
}

#[test]
fn gpu_forward_equals_cpu_forward_on_an_odd_size_in_a_batch() {
    let cam = camera(90, 61);
    assert_forward_matches(&random_scene(400, (1.5, 8.0), 0.5, 2), &cam, 3);
}

#[test]
fn gpu_backward_equals_cpu_backward() {
    let t = test_gpu(arena());
    let cam = camera(64, 48);
    // A wide spread: part of the scene lies where the Jacobian is clamped.
    let scene = random_scene(120, (2.0, 6.0), 1.0, 3);
    let views = 2;
    let caps = SplatCapacities {
        max_gaussians: 120,
        max_views: views,
        width: 64,
        height: 48,
        max_intersections: 100_000,
    };
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    splat.upload_gaussians(&scene).unwrap();
    let poses = poses(views as usize);
    splat.render(&cam, &poses).unwrap();
    let px = 64 * 48;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
    let d_colour: Vec<f32> = (0..3 * px * views as usize)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let d_depth: Vec<f32> = (0..px * views as usize)
        .map(|_| rng.random_range(-0.2..0.2))
        .collect();
    let d_alpha: Vec<f32> = (0..px * views as usize)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let gpu = splat.backward(&d_colour, &d_depth, &d_alpha).unwrap();
    // The CPU reference, summed over the views.
    let mut cpu_g = vec![[0.0f64; 14]; scene.len()];
    let mut cpu_pose = Vec::new();
    for (v, pose) in poses.iter().enumerate() {
        let dc: Vec<[f64; 3]> = (0..px)
            .map(|k| [0, 1, 2].map(|c| d_colour[3 * (v * px + k) + c] as f64))
            .collect();
        let dd: Vec<f64> = (0..px).map(|k| d_depth[v * px + k] as f64).collect();
        let da: Vec<f64> = (0..px).map(|k| d_alpha[v * px + k] as f64).collect();
        let g = cpu::backward(&scene, &cam, pose, &dc, &dd, &da);
        for (acc, gi) in cpu_g.iter_mut().zip(&g.gaussians) {
            for p in 0..14 {
                acc[p] += gi[p];
            }
        }
        cpu_pose.push(g.pose);
    }
    let kinds: [(&str, std::ops::Range<usize>); 5] = [
        ("mean", 0..3),
        ("log_scale", 3..6),
        ("rotation", 6..10),
        ("colour", 10..13),
        ("opacity", 13..14),
    ];
    for (name, range) in kinds {
        let scale = cpu_g
            .iter()
            .flat_map(|g| g[range.clone()].iter())
            .fold(0.0f64, |m, v| m.max(v.abs()));
        let mut worst = 0.0f64;
        for (c, g) in cpu_g.iter().zip(&gpu.gaussians) {
            for p in range.clone() {
                let err = (g[p] as f64 - c[p]).abs() / c[p].abs().max(1e-2 * scale);
                worst = worst.max(err);
            }
        }
        eprintln!("{name}: worst relative difference GPU vs CPU {worst:.2e}");
        assert!(
            scale > 0.0 && worst <= 1e-2,
            "{name}: GPU and CPU gradients differ by {worst:.2e} (relative)"
        );
    }
    for (v, (g, c)) in gpu.poses.iter().zip(&cpu_pose).enumerate() {
        let scale = c.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        for k in 0..6 {
            let err = (g[k] as f64 - c[k]).abs() / c[k].abs().max(1e-2 * scale);
            assert!(
                err <= 1e-2,
                "view {v} pose component {k}: GPU {} CPU {} ({err:.2e})",
                g[k],
                c[k]
            );
        }
    }
    drop(splat);
    t.finish();
}

#[test]
fn overflow_drops_the_farthest_and_reports_it() {
    let t = test_gpu(arena());
    let cam = camera(64, 48);
    let scene = random_scene(400, (1.0, 9.0), 0.45, 5);
    let caps = SplatCapacities {
        max_gaussians: 400,
        max_views: 1,
        width: 64,
        height: 48,
        max_intersections: 300,
    };
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    splat.upload_gaussians(&scene).unwrap();
    let pose = poses(1);
    let stats = splat.render(&cam, &pose).unwrap();
    assert!(stats.dropped > 0, "the scene overflows a capacity of 300");
    assert!(stats.intersections <= 300);
    assert!(
        stats.max_depth.is_finite() && stats.max_depth > 1.0 && stats.max_depth < 9.0,
        "cutoff {}",
        stats.max_depth
    );
    // What is drawn is exactly the scene nearer than the cutoff.
    let near: Vec<Gaussian> = scene
        .iter()
        .copied()
        .filter(|g| {
            pose[0]
                .world_to_camera_point(&nalgebra::Vector3::new(
                    g.mean[0] as f64,
                    g.mean[1] as f64,
                    g.mean[2] as f64,
                ))
                .z
                < stats.max_depth as f64
        })
        .collect();
    assert!(near.len() < scene.len());
    let gpu = splat.read_view(0).unwrap();
    let cpu = cpu::render(&near, &cam, &pose[0]);
    let err = (0..cpu.alpha.len())
        .map(|k| (gpu.alpha[k] as f64 - cpu.alpha[k]).abs())
        .fold(0.0, f64::max);
    assert!(
        err <= 2e-3,
        "the kept part differs from the CPU render of the near Gaussians by {err:.2e}"
    );
    // The same frame again drops the same.
    let again = splat.render(&cam, &pose).unwrap();
    assert_eq!(
        (again.dropped, again.intersections),
        (stats.dropped, stats.intersections)
    );
    drop(splat);
    t.finish();
}

#[test]
fn rendering_is_deterministic_and_bad_requests_are_errors() {
    let t = test_gpu(arena());
    let cam = camera(48, 32);
    let scene = random_scene(200, (2.0, 6.0), 0.45, 6);
    let caps = SplatCapacities {
        max_gaussians: 200,
        max_views: 2,
        width: 48,
        height: 32,
        max_intersections: 50_000,
    };
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    assert!(splat.render(&cam, &poses(1)).is_err(), "nothing uploaded");
    splat.upload_gaussians(&scene).unwrap();
    splat.render(&cam, &poses(1)).unwrap();
    let a = splat.read_view(0).unwrap();
    splat.render(&cam, &poses(1)).unwrap();
    let b = splat.read_view(0).unwrap();
    assert_eq!(a.colour, b.colour);
    assert!(splat.render(&cam, &poses(3)).is_err(), "3 views exceed 2");
    assert!(
        splat.render(&camera(64, 32), &poses(1)).is_err(),
        "wrong size"
    );
    assert!(splat
        .upload_gaussians(&random_scene(201, (2.0, 6.0), 0.4, 1))
        .is_err());
    assert!(
        splat.read_view(1).is_err(),
        "only one view in the last batch"
    );
    drop(splat);
    t.finish();
}

#[test]
fn gpu_adam_equals_the_cpu_reference_and_training_lowers_the_loss() {
    use gsreloc::train::adam::{adam_cpu, AdamConfig, GpuAdam};
    let t = test_gpu(arena());
    let cam = camera(48, 32);
    let scene = random_scene(150, (2.0, 6.0), 0.45, 8);
    let caps = SplatCapacities {
        max_gaussians: 150,
        max_views: 1,
        width: 48,
        height: 32,
        max_intersections: 50_000,
    };
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    splat.upload_gaussians(&scene).unwrap();
    let mut adam = GpuAdam::new(&t.gpu, &t.arena, &splat).unwrap();
    let cfg = AdamConfig::default();
    // The target: the same scene with other colours; the loss is plain L2 on colour.
    let target_scene: Vec<Gaussian> = scene
        .iter()
        .map(|g| Gaussian {
            colour: [g.colour[2], g.colour[0], g.colour[1]],
            ..*g
        })
        .collect();
    let target = cpu::render(&target_scene, &cam, &poses(1)[0]);
    let px = 48 * 32;
    let mut params: Vec<f32> = bytemuck::cast_slice(&scene).to_vec();
    let (mut m1, mut m2) = (vec![0.0f32; params.len()], vec![0.0f32; params.len()]);
    let mut losses = Vec::new();
    for step in 1..=5u32 {
        splat.render(&cam, &poses(1)).unwrap();
        let img = splat.read_view(0).unwrap();
        let mut d_colour = vec![0.0f32; 3 * px];
        let mut loss = 0.0;
        for k in 0..px {
            for c in 0..3 {
                let d = img.colour[k][c] - target.colour[k][c] as f32;
                loss += (d * d) as f64;
                d_colour[3 * k + c] = 2.0 * d;
            }
        }
        losses.push(loss);
        let grads = splat
            .backward(&d_colour, &vec![0.0; px], &vec![0.0; px])
            .unwrap();
        adam.step(&cfg, 150).unwrap();
        let flat: Vec<f32> = grads.gaussians.iter().flatten().copied().collect();
        adam_cpu(&cfg, step, &mut params, &flat, &mut m1, &mut m2);
        let gpu_params: Vec<f32> =
            bytemuck::cast_slice(&splat.download_gaussians().unwrap()).to_vec();
        let err = gpu_params
            .iter()
            .zip(&params)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            err < 1e-5,
            "step {step}: GPU Adam differs from the reference by {err}"
        );
    }
    assert!(
        losses.windows(2).all(|w| w[1] < w[0]) && losses[4] < 0.9 * losses[0],
        "the loss falls: {losses:?}"
    );
    drop((adam, splat));
    t.finish();
}

#[test]
fn densification_statistics_and_adam_moments_come_back_from_the_gpu() {
    use gsreloc::train::adam::{AdamConfig, GpuAdam};
    let t = test_gpu(arena());
    let cam = camera(64, 48);
    let mut scene = random_scene(90, (2.0, 6.0), 0.6, 12);
    // One Gaussian behind the camera: not in view, so no statistic.
    scene[0].mean = [0.0, 0.0, -3.0];
    let caps = SplatCapacities {
        max_gaussians: 90,
        max_views: 1,
        width: 64,
        height: 48,
        max_intersections: 50_000,
    };
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    splat.upload_gaussians(&scene).unwrap();
    let pose = poses(1)[0];
    splat.render(&cam, &[pose]).unwrap();
    let px = 64 * 48;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
    let d_colour: Vec<f32> = (0..3 * px).map(|_| rng.random_range(-1.0..1.0)).collect();
    let (zeros, d_alpha): (Vec<f32>, Vec<f32>) = (
        vec![0.0; px],
        (0..px).map(|_| rng.random_range(-1.0..1.0)).collect(),
    );
    splat
        .backward_on_device(&d_colour, &zeros, &d_alpha)
        .unwrap();
    let (mut grads, mut visible) = (Vec::new(), Vec::new());
    splat.read_mean_gradients(&mut grads, &mut visible).unwrap();
    let dc: Vec<[f64; 3]> = d_colour
        .chunks_exact(3)
        .map(|c| [c[0] as f64, c[1] as f64, c[2] as f64])
        .collect();
    let da: Vec<f64> = d_alpha.iter().map(|&v| v as f64).collect();
    let cpu_g = cpu::backward(&scene, &cam, &pose, &dc, &vec![0.0; px], &da);
    assert!(!visible[0]);
    let scale = cpu_g
        .mean2d
        .iter()
        .flatten()
        .fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(scale > 0.0);
    for i in 0..scene.len() {
        let in_view = cpu::project(&scene[i], &cam, &pose)
            .is_some_and(|p| p.tiles[0] < p.tiles[1] && p.tiles[2] < p.tiles[3]);
        assert_eq!(visible[i], in_view, "Gaussian {i}");
        for c in 0..2 {
            let err = (grads[i][c] as f64 - cpu_g.mean2d[i][c]).abs() / scale;
            assert!(
                err < 1e-3,
                "Gaussian {i}: {:?} against {:?}",
                grads[i],
                cpu_g.mean2d[i]
            );
        }
    }
    // Adam's moments: one step, read back, replaced, read back again.
    let mut adam = GpuAdam::new(&t.gpu, &t.arena, &splat).unwrap();
    adam.step(&AdamConfig::default(), 90).unwrap();
    let [m1, m2] = adam.download_moments(90).unwrap();
    assert!(m1.iter().flatten().any(|&v| v != 0.0));
    assert!(m2.iter().flatten().all(|&v| v >= 0.0));
    let swapped = [m2.clone(), m1.clone()];
    adam.upload_moments([&swapped[0], &swapped[1]]).unwrap();
    let [a, b] = adam.download_moments(90).unwrap();
    assert_eq!(a, m2);
    assert_eq!(b, m1);
    drop((adam, splat));
    t.finish();
}

/// A double-buffered renderer keeps rendering the current scene while the next is staged in
/// the other half, renders the staged one after the swap (equal to the CPU reference of it),
/// and a single-buffered one refuses to stage.
#[test]
fn a_staged_scene_renders_only_after_the_swap() {
    let t = test_gpu(arena());
    let cam = camera(64, 48);
    let a = random_scene(30, (2.0, 8.0), 1.5, 21);
    let b = random_scene(20, (2.0, 8.0), 1.5, 22);
    let caps = SplatCapacities {
        max_gaussians: 30,
        max_views: 1,
        width: cam.width,
        height: cam.height,
        max_intersections: 200_000,
    };
    let pose = poses(1);
    let mut splat = GpuSplatter::double_buffered(&t.gpu, &t.arena, caps).unwrap();
    let colour = |s: &mut GpuSplatter| {
        s.render(&cam, &pose).unwrap();
        s.read_view(0).unwrap().colour
    };
    splat.upload_gaussians(&a).unwrap();
    let before = colour(&mut splat);
    splat.stage_gaussians(&b).unwrap();
    assert_eq!(
        colour(&mut splat),
        before,
        "staging changed the rendered scene"
    );
    assert_eq!(splat.gaussian_count(), 30);
    splat.swap_halves().unwrap();
    assert_eq!(splat.gaussian_count(), 20);
    let after = colour(&mut splat);
    let reference = cpu::render(&b, &cam, &pose[0]);
    let worst = after
        .iter()
        .zip(&reference.colour)
        .flat_map(|(g, c)| (0..3).map(move |k| (g[k] as f64 - c[k]).abs()))
        .fold(0.0, f64::max);
    assert!(
        worst < 2e-3,
        "the swapped-in scene differs from its CPU render by {worst}"
    );
    assert_eq!(
        splat.download_gaussians().unwrap(),
        b,
        "the active half reads back"
    );
    let mut single = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    assert!(single.stage_gaussians(&b).is_err());
    drop(splat);
    drop(single);
    t.finish();
}

/// The search's stand-in for the demo map's submap (`loc::search::stand_in`) renders, at the
/// search's 1/8 size, what the whole submap does, from a fraction of its Gaussians.
#[test]
fn the_search_stand_in_renders_the_submap_at_the_search_size_from_a_fraction() {
    use gsreloc::geom::kitti360::{level_camera, perturb};
    use gsreloc::loc::ncc::{ncc_one, search_image};
    use gsreloc::loc::search::{stand_in, SearchConfig};
    use gsreloc::map::{submap, TileSet};
    let map = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("maptiles/town");
    let set = TileSet::open(&map).unwrap();
    let search = SearchConfig::default();
    let small = set.camera().unwrap().box_filtered(search.downsample);
    let m = &set.manifest;
    let (x, y) = (
        (m.bounds_min[0] + m.bounds_max[0]) / 2.0,
        (m.bounds_min[1] + m.bounds_max[1]) / 2.0,
    );
    let sub = submap::select(&set, x, y, 150.0, m.gaussians as usize).unwrap();
    let mut z: Vec<f32> = sub.gaussians.iter().map(|g| g.mean[2]).collect();
    z.sort_by(f32::total_cmp);
    let ground = z[z.len() / 20] as f64;
    let base = level_camera(nalgebra::Vector3::new(x, y, ground + 1.6), 0.0);
    let coarse = stand_in(&sub.gaussians, search.range_xy, &small, [x, y]);
    println!(
        "stand-in: {} of {} Gaussians",
        coarse.len(),
        sub.gaussians.len()
    );
    assert!(coarse.len() * 4 < sub.gaussians.len());
    let caps = SplatCapacities::single_view(sub.gaussians.len(), small.width, small.height);
    let t = test_gpu(caps.arena(0));
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    let (w, h) = (small.width as usize, small.height as usize);
    let render = |splat: &mut GpuSplatter, pose: &gsreloc::geom::CameraToWorld| {
        splat.render(&small, &[pose.inverse()]).unwrap();
        let luma = splat.read_view(0).unwrap().luma_over([0.0; 3]);
        search_image(luma, w, h, search.local_radius as usize)
    };
    // Views around the turn, 10 m along the street, and 15 m off it: where the search looks.
    let views = [
        base,
        perturb(&base, 0.0, 0.0, 90f64.to_radians()),
        perturb(&base, 10.0, 0.0, 0.0),
        perturb(&base, 0.0, 15.0, 180f64.to_radians()),
    ];
    splat.upload_gaussians(&sub.gaussians).unwrap();
    let full: Vec<_> = views.iter().map(|v| render(&mut splat, v)).collect();
    splat.upload_gaussians(&coarse).unwrap();
    for (k, v) in views.iter().enumerate() {
        let score = ncc_one(&full[k], &render(&mut splat, v));
        // Another view of the street, 10 m on, scores 0.12 (checked below).
        println!("view {k}: NCC of the stand-in's render against the submap's {score:.3}");
        assert!(score > 0.8, "view {k}: {score}");
    }
    let other = ncc_one(&full[0], &full[2]);
    println!("two views 10 m apart: {other:.3}");
    assert!(other < 0.5, "two views 10 m apart score {other}");
    drop(splat);
    t.finish();
}

/// Many Gaussians on few tiles: each binning chunk walks a long share, where llvmpipe's
/// cap on a workgroup's loop iterations once cut chunks short without a word (7% of this
/// scene's intersections alone, more in a batch). The GPU must bin every intersection:
/// its render equals the CPU reference's, and a batch of the same view twice renders it
/// twice over, to the bit.
#[test]
fn a_dense_scene_bins_every_intersection_alone_and_in_a_batch() {
    let scene = random_scene(300_000, (2.0, 30.0), 0.5, 3);
    let cam = camera(176, 48);
    let caps = SplatCapacities {
        max_views: 2,
        ..SplatCapacities::single_view(scene.len(), cam.width, cam.height)
    };
    let t = test_gpu(caps.arena(0));
    let mut splat = GpuSplatter::new(&t.gpu, &t.arena, caps).unwrap();
    splat.upload_gaussians(&scene).unwrap();
    let pose = poses(1)[0];
    let alone = splat.render(&cam, &[pose]).unwrap();
    let single = splat.read_view(0).unwrap();
    let cpu = cpu::render(&scene, &cam, &pose);
    let err = single
        .colour
        .iter()
        .zip(&cpu.colour)
        .flat_map(|(g, c)| (0..3).map(move |k| (g[k] as f64 - c[k]).abs()))
        .fold(0.0f64, f64::max);
    assert!(
        err <= 2e-3,
        "colour differs from the CPU reference by {err:.2e}"
    );
    let both = splat.render(&cam, &[pose, pose]).unwrap();
    println!(
        "intersections: {} alone, {} for two copies",
        alone.intersections, both.intersections
    );
    assert_eq!(both.intersections, 2 * alone.intersections);
    for v in 0..2 {
        assert_eq!(
            splat.read_view(v).unwrap().colour,
            single.colour,
            "view {v}"
        );
    }
    drop(splat);
    t.finish();
}
