//! `gsreloc track`: the tracking daemon. Frames from a source, poses to the sinks, metrics
//! at intervals and at exit; SIGINT or SIGTERM finishes the frame, flushes and exits 0;
//! SIGHUP opens the map again between frames (a new bake renamed over its folder).

use std::path::PathBuf;

#[cfg(feature = "opencv")]
use gsreloc::daemon::config::TrackConfig;
use gsreloc::daemon::sink::SinkSpec;
use gsreloc::daemon::source::SourceSpec;

#[derive(clap::Args, Debug)]
pub struct TrackArgs {
    #[arg(long, required_unless_present = "print_config")]
    pub map: Option<PathBuf>,
    /// replay:<dataset root>, socket:<path> or stdin.
    #[arg(long, required_unless_present = "print_config")]
    pub source: Option<SourceSpec>,
    /// tum:<path>, jsonl:- or jsonl:<socket path>; may be repeated.
    #[arg(long)]
    pub sink: Vec<SinkSpec>,
    /// TOML with the thresholds and budgets (see --print-config).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the default configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Open the map only if this public key (from `gsreloc keygen`) signed it as it is.
    #[arg(long)]
    pub trusted_key: Option<PathBuf>,
    /// The first frame's prior, x,y,yaw[,z] (metres, degrees). A replay without it starts
    /// from its first frame's ground truth moved by the configured noise.
    #[arg(long, allow_hyphen_values = true)]
    pub prior: Option<String>,
    #[arg(long, default_value_t = 1.55)]
    pub camera_height: f64,
    /// Replay: wait for the tracker instead of dropping frames (evaluation).
    #[arg(long)]
    pub every_frame: bool,
    /// Replay: frames a-b (default: the manifest's query drive).
    #[arg(long)]
    pub frames: Option<String>,
    /// Replay: the first two frames, then every Nth. With `--every-frame` this is what a
    /// tracker that keeps up with one frame in N sees, without the wall clock's say in which
    /// frames those are: the second frame is the one the loop holds behind a relocalization.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Replay: a 7-Scenes RGB-D dataset.
    #[arg(long)]
    pub rgbd: bool,
    /// The rig's calibration: a KITTI-360 root whose `calibration/` places the camera on the
    /// vehicle (a replay of a KITTI-360 root reads its own). Without one the camera is the
    /// vehicle.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Replay: also write the replayed frames' ground truth here (TUM), for `eval live`.
    #[arg(long)]
    pub gt_out: Option<PathBuf>,
}

#[cfg(not(feature = "opencv"))]
pub fn run(_: &TrackArgs) -> anyhow::Result<()> {
    anyhow::bail!("track uses OpenCV (PnP): build with the `opencv` feature")
}

#[cfg(feature = "opencv")]
pub fn run(a: &TrackArgs) -> anyhow::Result<()> {
    imp::run(a)
}

#[cfg(feature = "opencv")]
pub fn config(a: &TrackArgs) -> anyhow::Result<TrackConfig> {
    Ok(match &a.config {
        Some(p) => TrackConfig::read(p)?,
        None => TrackConfig::default(),
    })
}

#[cfg(feature = "opencv")]
mod imp {
    use super::*;
    use std::sync::Arc;

    use anyhow::Context;
    use gsreloc::daemon::sink::Sink;
    use gsreloc::daemon::tracker::Tracker;
    use gsreloc::daemon::{install_signal_handlers, run_loop, source, LoopConfig, Source};
    use gsreloc::data::drive::Drive;
    use gsreloc::data::kitti360::Calibration;
    use gsreloc::data::tum::{self, Stamped};
    use gsreloc::geom::kitti360::perturb;
    use gsreloc::map::TileSet;
    use rand::{Rng, SeedableRng};

    pub fn run(a: &TrackArgs) -> anyhow::Result<()> {
        let cfg = config(a)?;
        if a.print_config {
            print!("{}", cfg.to_toml());
            return Ok(());
        }
        let (Some(map), Some(spec)) = (&a.map, &a.source) else {
            anyhow::bail!("--map and --source are needed");
        };
        crate::cmd::keys::check_trusted(map, a.trusted_key.as_ref())?;
        let set = Arc::new(TileSet::open(map)?);
        let gpu = crate::cmd::open_device()?;
        let cam = set.camera()?;
        let mut prior = match &a.prior {
            Some(p) => Some(crate::cmd::localize::prior_pose(p, &set, a.camera_height)?),
            None => None,
        };
        let mut camera_to_vehicle = match &a.calibration {
            Some(root) => Some(Calibration::read(root)?.camera_to_vehicle()),
            None => None,
        };
        let source: Source = match spec.clone() {
            SourceSpec::Replay(root) => {
                let drive = Drive::open(&root, a.rgbd, a.frames.as_deref())?;
                camera_to_vehicle = camera_to_vehicle.or(drive.camera_to_vehicle());
                anyhow::ensure!(a.stride >= 1, "--stride {}: expected 1 or more", a.stride);
                let frames = strided(drive.frames(), a.stride);
                let first = frames.first().context("the replay has no frames")?;
                if prior.is_none() {
                    let mut rng = rand_pcg::Pcg64::seed_from_u64(cfg.replay.seed);
                    let (n, d) = (cfg.prior.error_m, cfg.prior.error_deg);
                    prior = Some(perturb(
                        &first.cam_to_world,
                        rng.random_range(-n..=n),
                        rng.random_range(-n..=n),
                        rng.random_range(-d..=d).to_radians(),
                    ));
                }
                if let Some(p) = &a.gt_out {
                    let gt: Vec<Stamped> = frames
                        .iter()
                        .map(|f| Stamped {
                            timestamp: f.timestamp,
                            pose: f.cam_to_world,
                        })
                        .collect();
                    tum::write(p, &gt)?;
                }
                let speed = cfg.replay.speed;
                Box::new(move |ing| source::replay(&drive, &frames, speed, ing))
            }
            SourceSpec::Socket(path) => {
                let access = cfg.socket.clone();
                Box::new(move |ing| source::serve_socket(&path, &access, ing))
            }
            SourceSpec::Stdin => Box::new(source::read_stdin),
        };
        let prior = prior.context("--prior x,y,yaw is needed for a socket or stdin source")?;
        let sinks = a
            .sink
            .iter()
            .map(|s| Sink::open(s, &cfg.socket))
            .collect::<Result<Vec<_>, _>>()
            .map_err(anyhow::Error::msg)?;
        tracing::info!(
            "tracking {}x{} frames on {}",
            cam.width,
            cam.height,
            gpu.info().name
        );
        // SIGHUP opens the map's folder again (a map renamed over it by `gsreloc-pack`),
        // checked as it was at the start.
        let (dir, key) = (map.clone(), a.trusted_key.clone());
        let reopen = move || {
            crate::cmd::keys::check_trusted(&dir, key.as_ref()).map_err(|e| format!("{e:#}"))?;
            TileSet::open(&dir).map_err(|e| e.to_string())
        };
        let mut tracker = Tracker::open(
            &gpu,
            Arc::clone(&set),
            cfg.clone(),
            camera_to_vehicle,
            prior,
        )?
        .with_reopen(Box::new(reopen));
        let loop_cfg = LoopConfig::new(&cfg, tracker.method(), a.every_frame);
        install_signal_handlers().context("installing the SIGINT, SIGTERM and SIGHUP handlers")?;
        let allocations = gpu.memory_allocations();
        let summary =
            run_loop(&mut tracker, source, sinks, &loop_cfg).map_err(anyhow::Error::msg)?;
        eprintln!("{summary}");
        eprintln!(
            "device memory allocations during the loop: {}",
            gpu.memory_allocations() - allocations
        );
        eprintln!("{}", serde_json::to_string(&summary)?);
        crate::cmd::save_pipeline_cache(&gpu);
        Ok(())
    }

    /// The first two of `frames`, then every `stride`th after the second (`--stride`).
    fn strided<T>(frames: Vec<T>, stride: usize) -> Vec<T> {
        frames
            .into_iter()
            .enumerate()
            .filter(|(k, _)| *k == 0 || (*k - 1) % stride == 0)
            .map(|(_, f)| f)
            .collect()
    }

    #[cfg(test)]
    mod tests {
        #[test]
        fn a_stride_keeps_the_first_two_frames_then_every_nth() {
            let kept = super::strided((0..12).collect(), 3);
            assert_eq!(kept, vec![0, 1, 4, 7, 10]);
            assert_eq!(super::strided((0..4).collect(), 1), vec![0, 1, 2, 3]);
        }
    }
}
