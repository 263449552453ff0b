//! `gsreloc localize`: one image and a coarse prior in, the pose and a JSON report out.

use std::path::PathBuf;

#[cfg(feature = "opencv")]
use anyhow::Context;

/// Search and refinement settings shared by `localize` and `eval single`.
#[derive(clap::Args, Debug, Clone)]
pub struct RelocArgs {
    /// Features: sift, orb or xfeat.
    #[arg(long, default_value = "xfeat")]
    pub features: String,
    /// The XFeat backbone (ONNX) [default: models/xfeat_backbone.onnx, beside the executable
    /// or in the repository it was built from; GSRELOC_MODELS names another folder].
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[arg(long, default_value_t = 1024)]
    pub max_keypoints: usize,
    /// The refinement's matcher between the query and a render: mnn (mutual nearest
    /// neighbours) or lighterglue (XFeat features only; models/lighterglue_L3.onnx), for the
    /// matcher comparison of docs/results.md.
    #[arg(long, default_value = "mnn")]
    pub matcher: String,
    /// The similarity a mutual-nearest-neighbour match must reach [default: the features'
    /// own, 0.82 for XFeat], for the matcher comparison's threshold sweep.
    #[arg(long)]
    pub min_similarity: Option<f32>,
    /// Search range around the prior in x and y, metres.
    #[arg(long, default_value_t = 15.0)]
    pub range: f64,
    #[arg(long, default_value_t = 2.0)]
    pub step_xy: f64,
    #[arg(long, default_value_t = 10.0)]
    pub step_yaw: f64,
    /// Search turn around the prior, ± degrees (180: the full turn). On a hand-held camera's
    /// map (`--rgbd`) the recovery after a failed refinement looks within ±range metres along
    /// each camera axis and ±yaw-range degrees about each; --range 0 is refinement only.
    #[arg(long, default_value_t = 180.0)]
    pub yaw_range: f64,
    /// Coarse grid first, then the fine grid around its best.
    #[arg(long)]
    pub coarse_to_fine: bool,
    /// Coarse-to-fine: rounds of 5 coarse places at most, a round searched only when every
    /// refinement before it failed [default: 4].
    #[arg(long)]
    pub coarse_rounds: Option<usize>,
    /// Coarse-to-fine: the coarse grid's steps, in steps of the fine grid [default: 2].
    #[arg(long)]
    pub coarse_factor: Option<f64>,
    /// Score each candidate at its own yaw only, not at the sideways shifts of a turn of up
    /// to half a yaw step (the search before those shifts, for comparison).
    #[arg(long)]
    pub no_yaw_shifts: bool,
    /// Score NCC on the search's images with their local brightness and contrast taken out,
    /// in windows of this radius (pixels of the reduced size; 0: on the luma itself)
    /// [default: 3].
    #[arg(long)]
    pub search_local_radius: Option<u32>,
    /// The best distinct candidates refined in turn until one succeeds [default: 5].
    #[arg(long)]
    pub refine_tries: Option<usize>,
    /// NCC renders at 1/n size.
    #[arg(long, default_value_t = 8)]
    pub search_downsample: u32,
    /// Refinement renders at 1/n size.
    #[arg(long, default_value_t = 2)]
    pub refine_downsample: u32,
    /// Refinement steps at most, each a render, matching and PnP [default: 6].
    #[arg(long)]
    pub refine_iterations: Option<u32>,
    /// Render keypoints where the render's alpha is below this are not lifted [default: 0.6].
    #[arg(long)]
    pub min_alpha: Option<f32>,
    /// Nor those whose 3x3 neighbourhood spans more than this relative depth, an edge
    /// [default: 0.15].
    #[arg(long)]
    pub max_depth_jump: Option<f32>,
    /// The joint solve over every step's inliers keeps those within this many pixels
    /// [default: 1.5].
    #[arg(long)]
    pub joint_px: Option<f32>,
    /// Photometric alignments after PnP, each against a fresh render (0: PnP's pose is
    /// the answer) [default: 0].
    #[arg(long)]
    pub align_renders: Option<u32>,
    /// The alignment leaves out render pixels more than this many metres below the camera
    /// (0: keeps all) [default: 0].
    #[arg(long)]
    pub align_max_drop: Option<f64>,
    /// Submap radius, metres.
    #[arg(long, default_value_t = 150.0)]
    pub radius: f64,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

#[derive(clap::Args, Debug)]
pub struct LocalizeArgs {
    #[arg(long)]
    pub map: PathBuf,
    #[arg(long)]
    pub image: PathBuf,
    /// x,y,yaw (metres, metres, degrees) and optionally z; without z the camera is put
    /// `--camera-height` above the lowest map points near (x, y).
    #[arg(long, allow_hyphen_values = true)]
    pub prior: String,
    #[arg(long, default_value_t = 1.55)]
    pub camera_height: f64,
    #[command(flatten)]
    pub reloc: RelocArgs,
}

#[cfg(not(feature = "opencv"))]
pub fn run(_: &LocalizeArgs) -> anyhow::Result<()> {
    anyhow::bail!("localize uses OpenCV (PnP): build with the `opencv` feature")
}

#[cfg(feature = "opencv")]
pub use imp::*;

#[cfg(feature = "opencv")]
mod imp {
    use super::*;
    use gsreloc::data::image::read_rgb;
    use gsreloc::features::{extractor, FeatureKind};
    use gsreloc::geom::kitti360::level_camera;
    use gsreloc::geom::PinholeCamera;
    use gsreloc::loc::align::AlignConfig;
    use gsreloc::loc::refine::RefineConfig;
    use gsreloc::loc::relocalize::{RelocConfig, Relocalizer, SearchConfig};
    use gsreloc::map::TileSet;
    use nalgebra::Vector3;

    pub fn config(a: &RelocArgs) -> RelocConfig {
        let d = RefineConfig::default();
        let ds = SearchConfig::default();
        RelocConfig {
            search: SearchConfig {
                range_xy: a.range,
                step_xy: a.step_xy,
                step_yaw_deg: a.step_yaw,
                yaw_range_deg: a.yaw_range.clamp(0.0, 180.0),
                coarse_to_fine: a.coarse_to_fine,
                coarse_rounds: a.coarse_rounds.unwrap_or(ds.coarse_rounds).max(1),
                coarse_factor: a.coarse_factor.unwrap_or(ds.coarse_factor).max(1.0),
                yaw_shifts: !a.no_yaw_shifts,
                local_radius: a.search_local_radius.unwrap_or(ds.local_radius),
                refine_tries: a.refine_tries.unwrap_or(ds.refine_tries).max(1),
                downsample: a.search_downsample.max(1),
                seed: a.seed,
                ..ds
            },
            refine: RefineConfig {
                max_iterations: a.refine_iterations.unwrap_or(d.max_iterations).max(1),
                min_alpha: a.min_alpha.unwrap_or(d.min_alpha),
                max_depth_jump: a.max_depth_jump.unwrap_or(d.max_depth_jump),
                joint_px: a.joint_px.unwrap_or(d.joint_px),
                ..d
            },
            align: AlignConfig {
                renders: a.align_renders.unwrap_or(AlignConfig::default().renders),
                max_drop_m: a
                    .align_max_drop
                    .unwrap_or(AlignConfig::default().max_drop_m),
                ..AlignConfig::default()
            },
            submap_radius: a.radius,
            refine_downsample: a.refine_downsample.max(1),
            ..RelocConfig::default()
        }
    }

    /// The map, the device, and the relocalizer for the map's camera.
    pub fn open(
        map: &std::path::Path,
        a: &RelocArgs,
    ) -> anyhow::Result<(TileSet, gsreloc::gpu::Gpu, PinholeCamera, Relocalizer)> {
        let set = TileSet::open(map)?;
        let gpu = crate::cmd::open_device()?;
        let (cam, reloc) = relocalizer(&gpu, &set, a)?;
        Ok((set, gpu, cam, reloc))
    }

    /// The map's camera, and the relocalizer for it.
    pub fn relocalizer(
        gpu: &gsreloc::gpu::Gpu,
        set: &TileSet,
        a: &RelocArgs,
    ) -> anyhow::Result<(PinholeCamera, Relocalizer)> {
        let cam = set.camera()?;
        let kind: FeatureKind = a.features.parse()?;
        let model = a.model.clone().unwrap_or_else(gsreloc::assets::xfeat_model);
        let f = extractor(kind, a.max_keypoints, Some(&model))?;
        let mut cfg = config(a);
        cfg.background = set.manifest.source.background.unwrap_or([0.0; 3]);
        cfg.max_gaussians = (set.manifest.gaussians as usize).clamp(1, cfg.max_gaussians);
        let mut reloc = Relocalizer::new(gpu, cam, cfg, f)?;
        if let Some(s) = a.min_similarity {
            reloc.set_min_similarity(s);
        }
        match (a.matcher.as_str(), kind) {
            ("mnn", _) => {}
            ("lighterglue", FeatureKind::Xfeat) => {
                let path = gsreloc::assets::lighterglue_model();
                reloc.use_lighterglue(gsreloc::features::lighterglue::LighterGlue::load(&path)?);
            }
            ("lighterglue", _) => anyhow::bail!("--matcher lighterglue needs --features xfeat"),
            (other, _) => anyhow::bail!("--matcher {other:?}: expected mnn or lighterglue"),
        }
        Ok((cam, reloc))
    }

    /// `x,y,yaw[,z]` (metres, degrees) as a level camera; without z, `height` above the
    /// road under (x, y).
    pub fn prior_pose(
        s: &str,
        set: &TileSet,
        height: f64,
    ) -> anyhow::Result<gsreloc::geom::CameraToWorld> {
        let (x, y, yaw, z) = parse_prior(s)?;
        let z = match z {
            Some(z) => z,
            None => camera_z(set, x, y, height)?,
        };
        Ok(level_camera(Vector3::new(x, y, z), yaw))
    }

    fn parse_prior(s: &str) -> anyhow::Result<(f64, f64, f64, Option<f64>)> {
        let v: Vec<f64> = s
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .with_context(|| format!("--prior {s:?}: expected x,y,yaw[,z] as numbers"))?;
        match v.as_slice() {
            [x, y, yaw] => Ok((*x, *y, yaw.to_radians(), None)),
            [x, y, yaw, z] => Ok((*x, *y, yaw.to_radians(), Some(*z))),
            _ => anyhow::bail!(
                "--prior {s:?}: expected x,y,yaw[,z] (3 or 4 numbers), got {}",
                v.len()
            ),
        }
    }

    /// The height of the lowest map points within 5 m of (x, y) (the road), plus `above`.
    fn camera_z(set: &TileSet, x: f64, y: f64, above: f64) -> anyhow::Result<f64> {
        let mut z: Vec<f32> = Vec::new();
        for (i, _) in set.within(x, y, 5.0)? {
            z.extend(set.gaussians_of(i)?.iter().map(|g| g.mean[2]));
        }
        anyhow::ensure!(
            !z.is_empty(),
            "the prior ({x:.1}, {y:.1}) lies outside every tile of {}",
            set.dir.display()
        );
        z.sort_by(f32::total_cmp);
        Ok(z[z.len() / 20] as f64 + above)
    }

    pub fn run(a: &LocalizeArgs) -> anyhow::Result<()> {
        let (set, gpu, cam, mut reloc) = open(&a.map, &a.reloc)?;
        let prior = prior_pose(&a.prior, &set, a.camera_height)?;
        let image = read_rgb(&a.image, Some((cam.width, cam.height)))?;
        let report = reloc.localize(&set, &image, &prior)?;
        println!(
            "{}: {:?} x {:.3} y {:.3} yaw {:.2} deg",
            a.image.display(),
            report.status,
            report.x,
            report.y,
            report.yaw_deg
        );
        println!("{}", serde_json::to_string_pretty(&report)?);
        crate::cmd::save_pipeline_cache(&gpu);
        Ok(())
    }
}
