//! `gsreloc eval keyframe-baseline`: the plain baseline that rendering has to beat on RGB-D
//! data. No map is rendered: each query is matched to the map frame nearest its prior (a
//! real image with its real depth), the matches lifted to 3D by that depth, and the pose
//! solved by PnP with RANSAC. Reported in the field's metrics, like `eval single --rgbd`,
//! from the same priors (the same seed draws the same perturbations).

use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct BaselineArgs {
    /// A 7-Scenes RGB-D folder.
    #[arg(long)]
    pub dataset: PathBuf,
    /// The frames the map was built from, `a-b`: the images retrieved.
    #[arg(long)]
    pub map_frames: String,
    /// The query frames, `a-b`.
    #[arg(long)]
    pub frames: String,
    /// Use every n-th query frame.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Prior noise, as `eval single --rgbd`: ±metres along each axis, a turn of ±degrees.
    #[arg(long, default_value_t = 0.15)]
    pub noise_xy: f64,
    #[arg(long, default_value_t = 10.0)]
    pub noise_yaw: f64,
    /// The priors' seed (`eval single`'s `--seed`).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value = "xfeat")]
    pub features: String,
    #[arg(long, default_value_t = 1024)]
    pub max_keypoints: usize,
    /// PnP's inlier threshold for a pose.
    #[arg(long, default_value_t = 25)]
    pub min_inliers: usize,
    /// Track instead: the first query's prior is drawn as above, every later one is the
    /// last pose found (the baseline's tracker, beside `gsreloc track --rgbd` on the same
    /// frames); writes `est.tum` and `gt.tum` for `gsreloc eval live`.
    #[arg(long)]
    pub track: bool,
    #[arg(long, default_value = "out/keyframe_baseline")]
    pub out: PathBuf,
}

#[cfg(not(feature = "opencv"))]
pub fn run(_: &BaselineArgs) -> anyhow::Result<()> {
    anyhow::bail!("the keyframe baseline uses OpenCV (PnP): build with the `opencv` feature")
}

#[cfg(feature = "opencv")]
pub fn run(a: &BaselineArgs) -> anyhow::Result<()> {
    use anyhow::Context;
    use gsreloc::data::manifest::parse_range;
    use gsreloc::data::rgbd::RgbdDataset;
    use gsreloc::data::tum::{self, Stamped};
    use gsreloc::eval::relocalization::{perturb_6dof, summarize, QueryError};
    use gsreloc::features::matching::match_mutual_cpu;
    use gsreloc::features::{extractor, FeatureKind};
    use gsreloc::geom::pose::pose_delta;
    use gsreloc::loc::refine::{pnp_step_from, Evidence, Lifted, RefineConfig};
    use rand::SeedableRng;
    use std::io::Write;

    let range = |s: &str| parse_range(s).map_err(anyhow::Error::msg);
    let map = RgbdDataset::open(&a.dataset, Some(range(&a.map_frames)?))?;
    let queries = RgbdDataset::open(&a.dataset, Some(range(&a.frames)?))?;
    anyhow::ensure!(!map.frames.is_empty(), "no map frames in {}", a.map_frames);
    let kind: FeatureKind = a.features.parse()?;
    let model = gsreloc::assets::xfeat_model();
    let mut features = extractor(kind, a.max_keypoints, Some(&model))?;
    let cfg = RefineConfig {
        min_inliers: a.min_inliers,
        ..RefineConfig::default()
    };
    let mut csv = super::queries_csv(
        &a.out,
        "frame,map_frame,matches,inliers,err_x_m,err_y_m,err_z_m,err_t_m,err_rot_deg,seconds,reason",
    )?;
    let mut rng = rand_pcg::Pcg64::seed_from_u64(a.seed);
    let picked: Vec<_> = queries.frames.iter().step_by(a.every.max(1)).collect();
    let bar = gsreloc::progress::Progress::new("queries", picked.len() as u64);
    let (mut errors, mut seconds) = (Vec::new(), 0.0);
    let cam = map.camera;
    let (mut last, mut estimates, mut truths) = (None, Vec::new(), Vec::new());
    for q in &picked {
        let t0 = std::time::Instant::now();
        let prior = match last {
            Some(p) if a.track => p,
            _ => perturb_6dof(&q.cam_to_world, a.noise_xy, a.noise_yaw, &mut rng),
        };
        // Retrieval by the prior: the map frame nearest it, a degree counting as a centimetre.
        let near = map
            .frames
            .iter()
            .min_by(|x, y| {
                let score = |f: &&gsreloc::data::rgbd::RgbdFrame| {
                    let (t, r) = pose_delta(&prior, &f.cam_to_world);
                    t + 0.01 * r
                };
                score(x).total_cmp(&score(y))
            })
            .context("no map frame")?;
        let query_features = features.extract(&queries.load_color(q.index)?.to_gray())?;
        let map_features = features.extract(&map.load_color(near.index)?.to_gray())?;
        let depth = map.load_depth(near.index)?.data;
        let alpha: Vec<f32> = depth.iter().map(|&d| (d > 0.0) as u8 as f32).collect();
        let matches = match_mutual_cpu(&query_features, &map_features, features.min_similarity());
        let lifted = Lifted {
            pose: &near.cam_to_world,
            depth: &depth,
            alpha: &alpha,
            features: &map_features,
        };
        let mut evidence = Evidence::default();
        let step = pnp_step_from(
            &cam,
            &lifted,
            &prior,
            &query_features,
            &matches,
            &cfg,
            &mut evidence,
        );
        let (pose, inliers, reason) = match step {
            Ok(s) => (Some(s.pose), s.inliers, String::new()),
            Err(e) => (None, 0, e.to_string()),
        };
        let e = QueryError::of(&q.cam_to_world, pose.as_ref());
        let timestamp = q.index as f64 / gsreloc::data::drive::RGBD_RATE_HZ;
        truths.push(Stamped {
            timestamp,
            pose: q.cam_to_world,
        });
        if let Some(p) = pose {
            last = Some(p);
            estimates.push(Stamped { timestamp, pose: p });
        }
        let s = t0.elapsed().as_secs_f64();
        seconds += s;
        writeln!(
            csv,
            "{},{},{},{inliers},{:.4},{:.4},{:.4},{:.4},{:.4},{s:.3},\"{}\"",
            q.index,
            near.index,
            matches.len(),
            e.offset_m.x,
            e.offset_m.y,
            e.offset_m.z,
            e.translation_m,
            e.rotation_deg,
            reason.replace('"', "'")
        )?;
        errors.push(e);
        bar.inc(1);
    }
    bar.finish();
    let f = summarize(&errors);
    println!(
        "Keyframe baseline ({} queries, {} with a pose; no pose counts as outside): median {:.1} cm, {:.2} deg; within 5 cm and 5 deg {:.1}%, within 2 cm and 2 deg {:.1}%; {:.2} s a query, no renders",
        f.queries,
        f.with_pose,
        f.median_translation_m * 100.0,
        f.median_rotation_deg,
        f.within_5cm_5deg * 100.0,
        f.within_2cm_2deg * 100.0,
        seconds / f.queries.max(1) as f64
    );
    println!("per query: {}", a.out.join("queries.csv").display());
    if a.track {
        let (est, gt) = (a.out.join("est.tum"), a.out.join("gt.tum"));
        tum::write(&est, &estimates)?;
        tum::write(&gt, &truths)?;
        println!(
            "tracked {} of {} frames ({} without a pose); trajectories: {} {}",
            estimates.len(),
            truths.len(),
            truths.len() - estimates.len(),
            est.display(),
            gt.display()
        );
    }
    Ok(())
}
