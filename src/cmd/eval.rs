//! `gsreloc eval single`: the paper's single-image protocol. Each query's ground-truth pose
//! is moved by uniform noise (±10 m in x and y, ±90 degrees in yaw, seeded); the relocalizer
//! starts from there. Success: the system reports success and the final error is under 1 m
//! and 5 degrees. Prints the paper's Table I layout, writes a CSV row per query and
//! histograms of the initial and refined errors.

#[cfg(feature = "opencv")]
use std::io::Write;
use std::path::PathBuf;

#[cfg(feature = "opencv")]
use anyhow::Context;

use super::localize::RelocArgs;
#[cfg(feature = "opencv")]
use gsreloc::eval::plot::{self, Line, Panel, ESTIMATE, HIGHLIGHT};

#[derive(clap::Subcommand, Debug)]
pub enum EvalCommand {
    /// Single-image relocalization from noisy priors (the paper's Table I).
    Single(SingleArgs),
    /// NCC against offsets in x and in yaw around a frame's true pose, as a picture (the
    /// paper's Fig. 4).
    NccProfile(ProfileArgs),
    /// A tracked trajectory against ground truth: APE and RPE (the paper's Table II), plots.
    Live(super::eval_live::LiveArgs),
    /// RGB-D relocalization without rendering: the nearest map frame's real image and depth,
    /// XFeat, PnP. The baseline `eval single --rgbd` is compared with.
    KeyframeBaseline(super::eval_baseline::BaselineArgs),
}

#[derive(clap::Args, Debug)]
pub struct ProfileArgs {
    #[arg(long)]
    pub map: PathBuf,
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub rgbd: bool,
    #[arg(long)]
    pub frame: u32,
    /// Offsets in x: ±range metres in steps.
    #[arg(long, default_value_t = 10.0)]
    pub x_range: f64,
    #[arg(long, default_value_t = 0.5)]
    pub x_step: f64,
    /// Offsets in yaw: ±range degrees in steps.
    #[arg(long, default_value_t = 90.0)]
    pub yaw_range: f64,
    #[arg(long, default_value_t = 5.0)]
    pub yaw_step: f64,
    #[arg(long, default_value = "out/ncc_profile.png")]
    pub out: PathBuf,
    #[command(flatten)]
    pub reloc: RelocArgs,
}

#[derive(clap::Args, Debug)]
pub struct SingleArgs {
    #[arg(long)]
    pub map: PathBuf,
    /// KITTI-360 root (or 7-Scenes with --rgbd).
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub rgbd: bool,
    /// Query frames `a-b` (default: the manifest's query drive).
    #[arg(long)]
    pub frames: Option<String>,
    /// Use every n-th query frame.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Prior noise: uniform in ±xy metres and ±yaw degrees (a car's x, y and heading). With
    /// --rgbd (a hand-held camera) in all six degrees of freedom: ±xy metres along each
    /// world axis, and a turn of ±yaw degrees about a uniformly random axis.
    #[arg(long, default_value_t = 10.0)]
    pub noise_xy: f64,
    #[arg(long, default_value_t = 90.0)]
    pub noise_yaw: f64,
    /// Folder for the CSV and the histograms.
    #[arg(long, default_value = "out/eval_single")]
    pub out: PathBuf,
    #[command(flatten)]
    pub reloc: RelocArgs,
}

pub fn run(c: &EvalCommand) -> anyhow::Result<()> {
    match c {
        EvalCommand::Single(a) => single(a),
        EvalCommand::NccProfile(a) => ncc_profile(a),
        EvalCommand::Live(a) => super::eval_live::live(a),
        EvalCommand::KeyframeBaseline(a) => super::eval_baseline::run(a),
    }
}

/// Mean and standard deviation.
#[cfg(feature = "opencv")]
fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64;
    (m, var.sqrt())
}

#[cfg(feature = "opencv")]
fn paste(
    img: &mut image::RgbImage,
    g: &gsreloc::data::image::GrayImage,
    x0: u32,
    y0: u32,
    scale: u32,
) {
    for y in 0..g.height * scale {
        for x in 0..g.width * scale {
            let v = g.get(x / scale, y / scale);
            if x0 + x < img.width() && y0 + y < img.height() {
                img.put_pixel(x0 + x, y0 + y, image::Rgb([v, v, v]));
            }
        }
    }
}

/// One NCC profile: the score against an offset, the best offset marked.
#[cfg(feature = "opencv")]
fn profile_panel<'a>(
    title: &str,
    x_label: &'a str,
    curve: &'a [(f64, f64)],
    best: &'a [(f64, f64)],
) -> Panel<'a> {
    Panel {
        title: title.into(),
        x_label,
        y_label: "NCC",
        lines: vec![
            Line {
                label: "NCC of the render against the query",
                points: curve,
                colour: ESTIMATE,
            },
            Line {
                label: "best",
                points: best,
                colour: HIGHLIGHT,
            },
        ],
        y_range: Some((-1.0, 1.0)),
        equal_aspect: false,
    }
}

#[cfg(not(feature = "opencv"))]
fn ncc_profile(_: &ProfileArgs) -> anyhow::Result<()> {
    anyhow::bail!("eval ncc-profile builds the relocalizer, which uses OpenCV")
}

#[cfg(feature = "opencv")]
fn ncc_profile(a: &ProfileArgs) -> anyhow::Result<()> {
    use gsreloc::geom::kitti360::perturb;

    let (set, gpu, _, mut reloc) = super::localize::open(&a.map, &a.reloc)?;
    let data =
        gsreloc::data::drive::Drive::open(&a.dataset, a.rgbd, Some(&format!("{0}-{0}", a.frame)))?;
    let truth = data
        .frames()
        .first()
        .map(|f| f.cam_to_world)
        .with_context(|| format!("no posed frame {}", a.frame))?;
    let query = data.image(a.frame)?;
    let offsets = |range: f64, step: f64| -> Vec<f64> {
        let n = (range / step).floor() as i64;
        (-n..=n).map(|k| k as f64 * step).collect()
    };
    let xs = offsets(a.x_range, a.x_step);
    let yaws = offsets(a.yaw_range, a.yaw_step);
    let along_x: Vec<_> = xs.iter().map(|&dx| perturb(&truth, dx, 0.0, 0.0)).collect();
    let along_yaw: Vec<_> = yaws
        .iter()
        .map(|&dy| perturb(&truth, 0.0, 0.0, dy.to_radians()))
        .collect();
    let sx = reloc.ncc_profile(&set, &query, &along_x)?;
    let syaw = reloc.ncc_profile(&set, &query, &along_yaw)?;
    println!("offset x (m), NCC");
    for (x, s) in xs.iter().zip(&sx) {
        println!("{x:.2}, {s:.4}");
    }
    println!("offset yaw (deg), NCC");
    for (y, s) in yaws.iter().zip(&syaw) {
        println!("{y:.1}, {s:.4}");
    }
    let all: Vec<(gsreloc::geom::CameraToWorld, f32)> = along_x
        .iter()
        .chain(&along_yaw)
        .copied()
        .zip(sx.iter().chain(&syaw).copied())
        .collect();
    let best = all
        .iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|b| b.0)
        .unwrap_or(truth);
    let worst = all
        .iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map(|b| b.0)
        .unwrap_or(truth);
    let (best_img, query_small) = reloc.search_view(&best, &query)?;
    let (worst_img, _) = reloc.search_view(&worst, &query)?;
    let curve = |offsets: &[f64], scores: &[f32]| -> Vec<(f64, f64)> {
        offsets
            .iter()
            .zip(scores)
            .map(|(&o, &s)| (o, s as f64))
            .collect()
    };
    let (cx, cyaw) = (curve(&xs, &sx), curve(&yaws, &syaw));
    let peak = |c: &[(f64, f64)]| -> Vec<(f64, f64)> {
        c.iter()
            .copied()
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .into_iter()
            .collect()
    };
    let (px, pyaw) = (peak(&cx), peak(&cyaw));
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    plot::panels(
        &a.out,
        &format!("NCC around the true pose of frame {}", a.frame),
        2,
        (560, 360),
        &[
            profile_panel("offset along x", "offset x [m]", &cx, &px),
            profile_panel("offset in yaw", "offset yaw [deg]", &cyaw, &pyaw),
        ],
    )?;
    // The renders beside the query: query | best | worst, at twice the search size.
    let (tw, th) = (query_small.width * 2, query_small.height * 2);
    let mut img = image::RgbImage::from_pixel(3 * tw + 20, th, image::Rgb([255, 255, 255]));
    paste(&mut img, &query_small, 0, 0, 2);
    paste(&mut img, &best_img, tw + 10, 0, 2);
    paste(&mut img, &worst_img, 2 * tw + 20, 0, 2);
    let views = a.out.with_extension("views.png");
    img.save(&views)
        .with_context(|| format!("{}: cannot write", views.display()))?;
    println!(
        "{}: NCC against x ({:.1}..{:.1} m) and yaw ({:.0}..{:.0} deg), the best marked; {}: query | best | worst render",
        a.out.display(),
        -a.x_range,
        a.x_range,
        -a.yaw_range,
        a.yaw_range,
        views.display()
    );
    super::save_pipeline_cache(&gpu);
    Ok(())
}

#[cfg(not(feature = "opencv"))]
fn single(_: &SingleArgs) -> anyhow::Result<()> {
    anyhow::bail!("eval single uses OpenCV (PnP): build with the `opencv` feature")
}

#[cfg(feature = "opencv")]
fn single(a: &SingleArgs) -> anyhow::Result<()> {
    use gsreloc::eval::relocalization::{perturb_6dof, summarize, QueryError};
    use gsreloc::geom::kitti360::{perturb, wrap_angle, yaw};
    use gsreloc::geom::pose::pose_delta;
    use gsreloc::loc::relocalize::Status;
    use rand::{Rng, SeedableRng};

    let (set, gpu, _, mut reloc) = super::localize::open(&a.map, &a.reloc)?;
    let data = gsreloc::data::drive::Drive::open(&a.dataset, a.rgbd, a.frames.as_deref())?;
    let queries: Vec<_> = data
        .frames()
        .into_iter()
        .map(|f| (f.index, f.cam_to_world))
        .step_by(a.every.max(1))
        .collect();
    anyhow::ensure!(!queries.is_empty(), "no query frames");
    let mut csv = super::queries_csv(
        &a.out,
        "frame,status,reason,init_dx,init_dy,init_dyaw_deg,err_dyaw_deg,err_x_m,err_y_m,err_z_m,err_t_m,err_rot_deg,candidates,refined,renders,best_ncc,matches,inliers,iterations,seconds",
    )?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(a.reloc.seed);
    let bar = gsreloc::progress::Progress::new("queries", queries.len() as u64);
    let (mut init, mut refined) = (Vec::new(), Vec::new());
    let mut successes = 0;
    let (mut renders, mut seconds) = (0usize, 0.0f64);
    let mut field = Vec::new();
    for (frame, truth) in &queries {
        let (nx, ny, nz, nyaw, prior) = if a.rgbd {
            let p = perturb_6dof(truth, a.noise_xy, a.noise_yaw, &mut rng);
            let (d, (_, turn)) = (p.centre() - truth.centre(), pose_delta(truth, &p));
            (d.x, d.y, d.z, turn.to_radians(), p)
        } else {
            let (nx, ny, nyaw) = (
                rng.random_range(-a.noise_xy..=a.noise_xy),
                rng.random_range(-a.noise_xy..=a.noise_xy),
                rng.random_range(-a.noise_yaw..=a.noise_yaw).to_radians(),
            );
            (nx, ny, 0.0, nyaw, perturb(truth, nx, ny, nyaw))
        };
        let image = data.image(*frame)?;
        let r = reloc.localize(&set, &image, &prior)?;
        let q = QueryError::of(truth, r.camera_to_world().as_ref());
        field.push(q);
        // 7-Scenes' world z is not up, so a heading about it is ill-conditioned: there the
        // rotation column is the whole rotation error.
        let (ex, ey, ez) = (q.offset_m.x.abs(), q.offset_m.y.abs(), q.offset_m.z.abs());
        let eyaw = match r.camera_to_world() {
            Some(_) if a.rgbd => q.rotation_deg,
            Some(_) => wrap_angle(r.yaw_deg.to_radians() - yaw(truth))
                .abs()
                .to_degrees(),
            None => f64::NAN,
        };
        let ok = r.status == Status::Success && ex.hypot(ey) < 1.0 && eyaw < 5.0;
        if ok {
            successes += 1;
            refined.push([ex, ey, ez, eyaw]);
        }
        init.push([nx.abs(), ny.abs(), nz.abs(), nyaw.abs().to_degrees()]);
        renders += r.renders;
        seconds += r.seconds.total;
        writeln!(
            csv,
            "{frame},{:?},\"{}\",{nx:.4},{ny:.4},{:.4},{eyaw:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{},{},{:.4},{},{},{},{:.3}",
            r.status,
            r.reason.replace('"', "'"),
            nyaw.to_degrees(),
            q.offset_m.x,
            q.offset_m.y,
            q.offset_m.z,
            q.translation_m,
            q.rotation_deg,
            r.candidates_scored,
            r.candidates_refined,
            r.renders,
            r.best_ncc,
            r.matches,
            r.inliers,
            r.iterations,
            r.seconds.total
        )?;
        bar.inc(1);
    }
    bar.finish();
    let col = |v: &[[f64; 4]], k: usize| -> Vec<f64> { v.iter().map(|e| e[k]).collect() };
    println!(
        "Success: {successes}/{} ({:.1}%)",
        queries.len(),
        100.0 * successes as f64 / queries.len() as f64
    );
    let n = queries.len() as f64;
    println!(
        "Cost: {:.0} renders and {:.1} s a query (mean)",
        renders as f64 / n,
        seconds / n
    );
    let f = summarize(&field);
    println!(
        "Field metrics ({} queries, {} with a pose; no pose counts as outside): median {:.1} cm, {:.2} deg; within 5 cm and 5 deg {:.1}%, within 2 cm and 2 deg {:.1}%",
        f.queries,
        f.with_pose,
        f.median_translation_m * 100.0,
        f.median_rotation_deg,
        f.within_5cm_5deg * 100.0,
        f.within_2cm_2deg * 100.0
    );
    let rot = if a.rgbd { "Rotation" } else { "Yaw" };
    println!("| | X (m) | Y (m) | Z (m) | {rot} (deg) |");
    println!("| --- | --- | --- | --- | --- |");
    for (name, v) in [("Init", &init), ("Refine", &refined)] {
        let cells: Vec<String> = (0..4)
            .map(|k| {
                let (m, s) = mean_std(&col(v, k));
                format!("{m:.3} ({s:.3})")
            })
            .collect();
        println!("| {name} | {} |", cells.join(" | "));
    }
    for (name, v, max) in [
        ("init", &init, a.noise_xy.max(a.noise_yaw)),
        ("refine", &refined, 1.0),
    ] {
        let xy: Vec<f64> = v.iter().map(|e| e[0].hypot(e[1])).collect();
        let xy_max = max.min(a.noise_xy * 1.5);
        plot::histogram(
            &a.out.join(format!("{name}_xy.png")),
            &format!("{name}: position error in x-y"),
            "error in x-y [m]",
            &xy,
            xy_max,
            12,
        )?;
        let yw: Vec<f64> = v.iter().map(|e| e[3]).collect();
        plot::histogram(
            &a.out.join(format!("{name}_yaw.png")),
            &format!("{name}: yaw error"),
            "yaw error [deg]",
            &yw,
            if name == "init" { a.noise_yaw } else { 5.0 },
            12,
        )?;
    }
    println!(
        "per query: {}; histograms in {}",
        a.out.join("queries.csv").display(),
        a.out.display()
    );
    super::save_pipeline_cache(&gpu);
    Ok(())
}
