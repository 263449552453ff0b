//! Writes the town and its drives as a KITTI-360 root, plus the manifest and the TUM ground
//! truth of each drive.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use anyhow::Context;
use gsreloc::data::kitti360::{format_timestamp, frame_file, write_velodyne};
use gsreloc::data::manifest::{Drive as ManifestDrive, Manifest, FORMAT};
use gsreloc::data::text::{format_3x4, format_4x4};
use gsreloc::data::{image, tum};

use crate::drive::{drives, Drive, Rig};
use crate::render::{render_camera, scan, LidarModel, World};
use crate::scene::Scene;
use crate::town::{build, Route};

pub const SEQUENCE: &str = "synth_town_0000_sync";
/// The recording's start, as KITTI-360 timestamps count it (seconds since the epoch).
pub const START_TIME: f64 = 1_700_000_000.0;

#[derive(Debug, Clone)]
pub struct SynthConfig {
    pub seed: u64,
    /// Image scale against KITTI-360's 1408x376.
    pub scale: f64,
    /// Length of the street centre line, metres.
    pub route_length: f64,
    pub map_frames: u32,
    /// Frames of the revisit drive at its cruising speed; it takes more, as it slows for the
    /// turn (`revisit_accel`).
    pub query_frames: u32,
    /// The most lateral, braking and accelerating the revisit car does, m/s^2 (infinite:
    /// constant speed through the turn).
    pub revisit_accel: f64,
    pub opposite_frames: u32,
    pub lidar_azimuth_step_deg: f64,
    pub threads: usize,
}

impl SynthConfig {
    /// 350 map frames and about 240 revisit frames over about 330 m of streets at 1408x376.
    pub fn default_preset() -> Self {
        SynthConfig {
            seed: 7,
            scale: 1.0,
            route_length: 330.0,
            map_frames: 350,
            query_frames: 190,
            // A car takes a 7 m radius corner at about 4.6 m/s; at the cruising speed of
            // 17 m/s it would pull 4 g.
            revisit_accel: 3.0,
            opposite_frames: 30,
            lidar_azimuth_step_deg: 0.09,
            threads: threads(),
        }
    }

    /// A small town for tests: 70 m, quarter-size images, a sparser LiDAR.
    pub fn small_preset() -> Self {
        SynthConfig {
            seed: 7,
            scale: 0.25,
            route_length: 70.0,
            map_frames: 40,
            query_frames: 24,
            // The test town's drives keep their frame counts.
            revisit_accel: f64::INFINITY,
            opposite_frames: 8,
            lidar_azimuth_step_deg: 0.72,
            threads: threads(),
        }
    }
}

fn threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
}

/// The generated world and drives, before anything is written.
pub struct Town {
    pub config: SynthConfig,
    pub world: World,
    pub rig: Rig,
    pub drives: Vec<Drive>,
}

impl Town {
    pub fn new(config: SynthConfig) -> Town {
        let route = Route::for_length(config.route_length);
        let scene = Scene::new(build(&route, config.seed), 4.0);
        let rig = Rig::new(config.scale, config.seed);
        let drives = drives(
            &route,
            &rig,
            config.map_frames,
            config.query_frames,
            config.opposite_frames,
            config.revisit_accel,
            config.seed,
        );
        Town {
            config,
            world: World { scene, route },
            rig,
            drives,
        }
    }

    pub fn lidar(&self) -> LidarModel {
        LidarModel::hdl64(self.config.lidar_azimuth_step_deg)
    }

    /// The moving objects of `drive` at `time`.
    pub fn movers(&self, drive: &Drive, time: f64) -> Vec<crate::scene::Object> {
        drive
            .movers
            .iter()
            .flat_map(|m| m.objects(&self.world.route, time))
            .collect()
    }
}

struct Paths {
    images: PathBuf,
    semantics: PathBuf,
    scans: PathBuf,
}

fn mkdir(p: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(p).with_context(|| format!("{}: cannot create the folder", p.display()))
}

fn write(p: &Path, text: String) -> anyhow::Result<()> {
    std::fs::write(p, text).with_context(|| format!("{}: cannot write", p.display()))
}

/// What was written.
pub struct Summary {
    pub frames: usize,
    pub bytes: u64,
    pub seconds: f64,
}

/// Writes the whole dataset under `out`, with a progress bar when `progress` is set.
pub fn write_dataset(town: &Town, out: &Path, progress: bool) -> anyhow::Result<Summary> {
    write_dataset_frames(town, out, progress, None)
}

/// The same, rendering images, semantics and scans only for the frames in `only` (poses,
/// times and ground truth are written for all): a stretch of one drive for a quick demo.
pub fn write_dataset_frames(
    town: &Town,
    out: &Path,
    progress: bool,
    only: Option<std::ops::RangeInclusive<u32>>,
) -> anyhow::Result<Summary> {
    let start = Instant::now();
    let seq = SEQUENCE;
    let paths = Paths {
        images: out
            .join("data_2d_raw")
            .join(seq)
            .join("image_00")
            .join("data_rect"),
        semantics: out
            .join("data_2d_semantics")
            .join("train")
            .join(seq)
            .join("image_00")
            .join("semantic"),
        scans: out
            .join("data_3d_raw")
            .join(seq)
            .join("velodyne_points")
            .join("data"),
    };
    for p in [
        &paths.images,
        &paths.semantics,
        &paths.scans,
        &out.join("calibration"),
        &out.join("data_poses").join(seq),
    ] {
        mkdir(p)?;
    }
    write_calibration(&town.rig, &out.join("calibration"))?;
    write_poses_and_times(town, out)?;
    write_ground_truth(town, out)?;

    let jobs: Vec<(usize, usize)> = town
        .drives
        .iter()
        .enumerate()
        .flat_map(|(d, drive)| (0..drive.frames.len()).map(move |f| (d, f)))
        .filter(|&(d, f)| {
            only.as_ref()
                .is_none_or(|r| r.contains(&town.drives[d].frames[f].index))
        })
        .collect();
    let bar = if progress {
        gsreloc::progress::Progress::new("rendering frames", jobs.len() as u64)
    } else {
        gsreloc::progress::Progress::hidden()
    };
    let next = AtomicUsize::new(0);
    let camera = town.rig.camera();
    let lidar = town.lidar();
    let result: anyhow::Result<()> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..town.config.threads.max(1))
            .map(|_| {
                scope.spawn(|| -> anyhow::Result<()> {
                    loop {
                        let k = next.fetch_add(1, Ordering::SeqCst);
                        let Some(&(d, f)) = jobs.get(k) else {
                            return Ok(());
                        };
                        let drive = &town.drives[d];
                        let frame = &drive.frames[f];
                        let movers = town.movers(drive, frame.time);
                        let t_wc = town.rig.cam0_to_world(&frame.imu_to_world);
                        let seed = town.config.seed ^ ((frame.index as u64) << 20);
                        let (rgb, labels) = render_camera(
                            &town.world,
                            &camera,
                            &t_wc,
                            &drive.lighting,
                            &movers,
                            seed,
                        );
                        image::write_rgb_png(
                            &paths.images.join(frame_file(frame.index, "png")),
                            &rgb,
                        )?;
                        image::write_gray_png(
                            &paths.semantics.join(frame_file(frame.index, "png")),
                            &labels,
                        )?;
                        let points = scan(
                            &town.world,
                            &town.rig.velo_to_world(&frame.imu_to_world),
                            &lidar,
                            &movers,
                            seed ^ 0x11da,
                        );
                        write_velodyne(&paths.scans.join(frame_file(frame.index, "bin")), &points)?;
                        bar.inc(1);
                    }
                })
            })
            .collect();
        for w in workers {
            w.join()
                .map_err(|_| anyhow::anyhow!("a rendering thread panicked"))??;
        }
        Ok(())
    });
    result?;
    bar.finish();
    Ok(Summary {
        frames: jobs.len(),
        bytes: folder_bytes(out),
        seconds: start.elapsed().as_secs_f64(),
    })
}

fn write_calibration(rig: &Rig, dir: &Path) -> anyhow::Result<()> {
    let p = &rig.calibration.p_rect_00;
    let p_line: Vec<String> = (0..3)
        .flat_map(|r| (0..4).map(move |c| format!("{:e}", p[(r, c)])))
        .collect();
    let r = &rig.calibration.r_rect_00;
    let r_line: Vec<String> = (0..3)
        .flat_map(|i| (0..3).map(move |j| format!("{:e}", r[(i, j)])))
        .collect();
    write(
        &dir.join("perspective.txt"),
        format!(
            "P_rect_00: {}\nR_rect_00: {}\nS_rect_00: {:e} {:e}\n",
            p_line.join(" "),
            r_line.join(" "),
            rig.calibration.image_size.0 as f64,
            rig.calibration.image_size.1 as f64
        ),
    )?;
    write(
        &dir.join("calib_cam_to_pose.txt"),
        format!("image_00: {}\n", format_3x4(&rig.calibration.cam_to_pose)),
    )?;
    write(
        &dir.join("calib_cam_to_velo.txt"),
        format!("{}\n", format_3x4(&rig.calibration.cam_to_velo)),
    )
}

fn write_poses_and_times(town: &Town, out: &Path) -> anyhow::Result<()> {
    let mut all: Vec<_> = town.drives.iter().flat_map(|d| d.frames.iter()).collect();
    all.sort_by_key(|f| f.index);
    let mut poses = String::new();
    let mut cams = String::new();
    for f in &all {
        poses.push_str(&format!("{} {}\n", f.index, format_3x4(&f.imu_to_world)));
        cams.push_str(&format!(
            "{} {}\n",
            f.index,
            format_4x4(&town.rig.cam0_to_world(&f.imu_to_world).0)
        ));
    }
    let dir = out.join("data_poses").join(SEQUENCE);
    write(&dir.join("poses.txt"), poses)?;
    write(&dir.join("cam0_to_world.txt"), cams)?;
    // One timestamp per frame index up to the last, as the recording has them; the LiDAR
    // fires a little before the camera.
    let last = all.last().map(|f| f.index).unwrap_or(0);
    let times = |offset: f64| {
        (0..=last)
            .map(|i| format_timestamp(START_TIME + i as f64 * 0.1 + offset) + "\n")
            .collect::<String>()
    };
    write(
        &out.join("data_2d_raw")
            .join(SEQUENCE)
            .join("image_00")
            .join("timestamps.txt"),
        times(0.0),
    )?;
    write(
        &out.join("data_3d_raw")
            .join(SEQUENCE)
            .join("velodyne_points")
            .join("timestamps.txt"),
        times(-0.004),
    )
}

fn write_ground_truth(town: &Town, out: &Path) -> anyhow::Result<()> {
    let mut drives = BTreeMap::new();
    for d in &town.drives {
        let name = format!("gt_{}.tum", d.name);
        let stamped: Vec<tum::Stamped> = d
            .frames
            .iter()
            .map(|f| tum::Stamped {
                timestamp: START_TIME + f.index as f64 * 0.1,
                pose: town.rig.cam0_to_world(&f.imu_to_world),
            })
            .collect();
        tum::write(&out.join(&name), &stamped)?;
        let (a, b) = (
            d.frames.first().map(|f| f.index).unwrap_or(0),
            d.frames.last().map(|f| f.index).unwrap_or(0),
        );
        drives.insert(
            d.name.to_string(),
            ManifestDrive {
                frames: format!("{a}-{b}"),
                tum: name,
                description: d.description.to_string(),
            },
        );
    }
    let c = &town.config;
    let manifest = Manifest {
        format: FORMAT.to_string(),
        sequence: SEQUENCE.to_string(),
        generator: format!(
            "gsreloc-synth {} seed {} scale {} route {} m",
            env!("CARGO_PKG_VERSION"),
            c.seed,
            c.scale,
            c.route_length
        ),
        drives,
    };
    manifest.write(out)?;
    Ok(())
}

fn folder_bytes(p: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(p) else {
        return 0;
    };
    entries
        .filter_map(|e| e.ok())
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => folder_bytes(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}
