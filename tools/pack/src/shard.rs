//! The sharded bake. `plan` cuts the drive into submap jobs and writes them to a plan file;
//! `train` trains one job (a job array's task, on any machine, in any order) into a shard;
//! `merge` checks the shards against the plan and writes the tile set. A job is one stretch
//! of `train.rs`: it starts from the initial Gaussians and needs nothing of another job,
//! so the merged map is the map `gsreloc-pack` bakes in one process. `compare` says how far
//! two tile sets are apart, Gaussian by Gaussian.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use gsreloc::gpu::{Gpu, GpuConfig};
use gsreloc::map::TileSet;
use gsreloc::splat::Gaussian;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::train::{self, DriveIndex, SubmapReport};
use super::{initial_gaussians, read_signing_key, train_stretches, write_map, Args, Drive};

/// The plan file's format and version: a plan of another version is refused.
const PLAN_FORMAT: &str = "gsreloc-pack plan";
const PLAN_VERSION: u32 = 1;
/// A shard's folder: its record and its Gaussians (56-byte records, as in the tile files).
const SHARD_FILE: &str = "shard.json";
const GAUSSIANS_FILE: &str = "gaussians.bin";

#[derive(Serialize, Deserialize)]
pub struct Plan {
    pub format: String,
    pub version: u32,
    /// SHA-256 of the version, the bake's arguments and its jobs: a shard names the plan it
    /// was trained for, and `merge` refuses a shard of another.
    pub id: String,
    pub args: Args,
    pub jobs: Vec<Job>,
}

/// One submap's training.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Job {
    /// The stretch of the drive, counted along it.
    pub stretch: usize,
    /// The Gaussians it owns: those whose nearest training frame lies at an arc length in
    /// `[from_m, to_m)` along the drive (`to_m` none: to its end).
    pub from_m: f64,
    pub to_m: Option<f64>,
    /// Gaussians this far beyond either end train with it and are not kept.
    pub margin_m: f64,
    /// Its training frames (the dataset's frame numbers).
    pub frames: Vec<u32>,
    /// The seed its training draws its frames and densification from.
    pub seed: u64,
}

impl Plan {
    fn new(args: Args, jobs: Vec<Job>) -> anyhow::Result<Plan> {
        let body = serde_json::to_vec(&(PLAN_VERSION, &args, &jobs))?;
        Ok(Plan {
            format: PLAN_FORMAT.into(),
            version: PLAN_VERSION,
            id: hex(&Sha256::digest(&body)[..8]),
            args,
            jobs,
        })
    }

    fn read(path: &Path) -> anyhow::Result<Plan> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let plan: Plan = serde_json::from_str(&text).with_context(|| {
            format!(
                "{}: not a gsreloc-pack plan (`gsreloc-pack plan` writes one)",
                path.display()
            )
        })?;
        anyhow::ensure!(
            plan.format == PLAN_FORMAT && plan.version == PLAN_VERSION,
            "{}: a plan of format {:?} version {}, expected {PLAN_FORMAT:?} version {PLAN_VERSION}: plan again",
            path.display(),
            plan.format,
            plan.version
        );
        let again = Plan::new(plan.args.clone(), plan.jobs.clone())?;
        anyhow::ensure!(
            again.id == plan.id,
            "{}: its id {} does not match its contents ({}): the file was edited; plan again",
            path.display(),
            plan.id,
            again.id
        );
        Ok(plan)
    }

    fn job(&self, index: usize, path: &Path) -> anyhow::Result<&Job> {
        self.jobs.get(index).with_context(|| {
            format!(
                "job {index}: {} has jobs 0-{}",
                path.display(),
                self.jobs.len().saturating_sub(1)
            )
        })
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes `bytes` to `path` through a file beside it and one rename, where `path` is free
/// or already holds what `ours` accepts; anything else there is left as it is.
fn replace_ours(path: &Path, bytes: &[u8], ours: impl Fn(&Path) -> bool) -> anyhow::Result<()> {
    anyhow::ensure!(
        !path.exists() || ours(path),
        "{} exists and is not a file gsreloc-pack wrote: left as it is",
        path.display()
    );
    let tmp = path.with_extension(format!("partial-{}", std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming onto {}", path.display()))?;
    Ok(())
}

/// `gsreloc-pack plan ARGS --out PLAN.json`: the bake's arguments and its jobs, one per
/// stretch of `--submap-length` metres of the drive.
pub fn plan(a: Args) -> anyhow::Result<()> {
    anyhow::ensure!(
        !a.road_only,
        "--road-only adds a road to a map: there is nothing to plan"
    );
    let drive = Drive::open(&a)?;
    let index = DriveIndex::new(&drive.poses()?);
    let jobs: Vec<Job> = index
        .stretches(a.submap_length)
        .iter()
        .map(|st| Job {
            stretch: st.index,
            from_m: st.lo,
            to_m: st.hi.is_finite().then_some(st.hi),
            margin_m: a.overlap,
            frames: st.frames.iter().map(|&k| drive.used[k]).collect(),
            seed: train::stretch_seed(a.seed, st.index),
        })
        .collect();
    let out = a.out.clone();
    // The plan's own path is no argument of the bake: the same bake planned twice is one plan.
    let args = Args {
        out: PathBuf::new(),
        ..a
    };
    let plan = Plan::new(args, jobs)?;
    let json = serde_json::to_vec_pretty(&plan)?;
    replace_ours(&out, &json, |p| Plan::read(p).is_ok())?;
    println!(
        "plan {} ({}): {} jobs over {} training frames",
        plan.id,
        out.display(),
        plan.jobs.len(),
        drive.used.len()
    );
    for (i, j) in plan.jobs.iter().enumerate() {
        let to = j
            .to_m
            .map_or("the end".to_string(), |t| format!("{t:.0} m"));
        println!(
            "  job {i}: stretch {}, {:.0} m to {to} (+{:.0} m margins), {} frames {}-{}, seed {}",
            j.stretch,
            j.from_m,
            j.margin_m,
            j.frames.len(),
            j.frames.first().unwrap_or(&0),
            j.frames.last().unwrap_or(&0),
            j.seed
        );
    }
    Ok(())
}

#[derive(Parser)]
pub struct TrainArgs {
    /// The plan (`gsreloc-pack plan`).
    #[arg(long)]
    plan: PathBuf,
    /// The job's index, from 0 (default: $SLURM_ARRAY_TASK_ID, else $JOB_COMPLETION_INDEX,
    /// a Kubernetes Indexed Job's).
    #[arg(long)]
    job: Option<usize>,
    /// The shard's folder, written beside itself and renamed into place.
    #[arg(long)]
    out: PathBuf,
}

/// The job's index: `--job`, or the scheduler's array index.
fn job_index(job: Option<usize>) -> anyhow::Result<usize> {
    if let Some(j) = job {
        return Ok(j);
    }
    for var in ["SLURM_ARRAY_TASK_ID", "JOB_COMPLETION_INDEX"] {
        if let Ok(v) = std::env::var(var) {
            return v
                .trim()
                .parse()
                .with_context(|| format!("${var} = {v:?}: expected a job index (0, 1, ...)"));
        }
    }
    anyhow::bail!(
        "no job index: give --job I, or run as a Slurm array task or a Kubernetes Indexed Job"
    )
}

/// What a shard holds besides its Gaussians.
#[derive(Serialize, Deserialize)]
struct ShardInfo {
    plan: String,
    job: usize,
    stretch: usize,
    gaussians: usize,
    /// SHA-256 of `gaussians.bin`.
    sha256: String,
    /// Seconds of the job: the point cloud, the initialisation, each training pass, all.
    cloud_s: f64,
    init_s: f64,
    total_s: f64,
    passes: [Option<PassInfo>; 2],
}

/// A training pass's report, as a shard keeps it.
#[derive(Serialize, Deserialize, Clone)]
struct PassInfo {
    frames: usize,
    gaussians_in: usize,
    gaussians_out: usize,
    cloned: usize,
    split: usize,
    pruned: usize,
    refused: usize,
    final_loss: f64,
    seconds: f64,
}

impl PassInfo {
    fn of(r: &SubmapReport) -> PassInfo {
        PassInfo {
            frames: r.frames,
            gaussians_in: r.gaussians_in,
            gaussians_out: r.gaussians_out,
            cloned: r.densify.cloned,
            split: r.densify.split,
            pruned: r.densify.pruned,
            refused: r.densify.refused,
            final_loss: r.final_loss,
            seconds: r.seconds,
        }
    }

    fn report(&self) -> SubmapReport {
        SubmapReport {
            frames: self.frames,
            gaussians_in: self.gaussians_in,
            gaussians_out: self.gaussians_out,
            densify: gsreloc::train::densify::DensifyReport {
                cloned: self.cloned,
                split: self.split,
                pruned: self.pruned,
                refused: self.refused,
            },
            final_loss: self.final_loss,
            seconds: self.seconds,
            ..SubmapReport::default()
        }
    }
}

impl ShardInfo {
    fn read(dir: &Path) -> anyhow::Result<ShardInfo> {
        let path = dir.join(SHARD_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!("{}: not a shard (no readable {SHARD_FILE})", dir.display())
        })?;
        serde_json::from_str(&text)
            .with_context(|| format!("{}: not a shard record", path.display()))
    }
}

/// `gsreloc-pack train --plan PLAN.json --job I --out DIR`: one job's stretch trained from
/// the initial Gaussians, its owned Gaussians written as a shard.
pub fn train(t: TrainArgs) -> anyhow::Result<()> {
    let plan = Plan::read(&t.plan)?;
    let i = job_index(t.job)?;
    let job = plan.job(i, &t.plan)?;
    let t0 = Instant::now();
    let a = &plan.args;
    let drive = Drive::open(a)?;
    let index = DriveIndex::new(&drive.poses()?);
    let stretch = index
        .stretches(a.submap_length)
        .into_iter()
        .find(|st| st.index == job.stretch)
        .filter(|st| {
            st.frames
                .iter()
                .map(|&k| drive.used[k])
                .eq(job.frames.iter().copied())
        })
        .with_context(|| {
            format!(
                "{}: the dataset no longer gives job {i}'s frames: plan again",
                a.dataset.display()
            )
        })?;
    let start = initial_gaussians(a, &drive)?;
    let gpu = Gpu::new(&GpuConfig::default())?;
    let mut trained = train_stretches(&gpu, a, &drive, &start.gaussians, &index, &[stretch])?;
    let Some(trained) = trained.pop() else {
        unreachable!("one stretch in, one out")
    };
    let bytes: &[u8] = bytemuck::cast_slice(&trained.gaussians);
    let info = ShardInfo {
        plan: plan.id.clone(),
        job: i,
        stretch: job.stretch,
        gaussians: trained.gaussians.len(),
        sha256: hex(&Sha256::digest(bytes)),
        cloud_s: start.cloud_s,
        init_s: start.init_s,
        total_s: t0.elapsed().as_secs_f64(),
        passes: [
            trained.coarse.as_ref().map(PassInfo::of),
            trained.fine.as_ref().map(PassInfo::of),
        ],
    };
    write_shard(&t.out, &info, bytes)?;
    println!(
        "job {i} of plan {}: stretch {}, {} frames, {} Gaussians into {} in {:.1} s (point cloud {:.1} s, training {:.1} s)",
        plan.id,
        job.stretch,
        job.frames.len(),
        info.gaussians,
        t.out.display(),
        info.total_s,
        info.cloud_s,
        info.passes.iter().flatten().map(|p| p.seconds).sum::<f64>()
    );
    Ok(())
}

/// The shard's folder written beside `dir` and renamed into place; a shard already there
/// (the job run again) is replaced, anything else is left as it is.
fn write_shard(dir: &Path, info: &ShardInfo, gaussians: &[u8]) -> anyhow::Result<()> {
    anyhow::ensure!(
        !dir.exists() || ShardInfo::read(dir).is_ok(),
        "{} exists and is not a shard: left as it is",
        dir.display()
    );
    let tmp = dir.with_extension(format!("partial-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    std::fs::write(tmp.join(GAUSSIANS_FILE), gaussians)?;
    std::fs::write(tmp.join(SHARD_FILE), serde_json::to_vec_pretty(info)?)?;
    if dir.exists() {
        let old = dir.with_extension(format!("old-{}", std::process::id()));
        std::fs::rename(dir, &old)?;
        std::fs::rename(&tmp, dir)?;
        std::fs::remove_dir_all(&old)?;
    } else {
        std::fs::rename(&tmp, dir)
            .with_context(|| format!("renaming {} onto {}", tmp.display(), dir.display()))?;
    }
    Ok(())
}

#[derive(Parser)]
pub struct JobsArgs {
    /// The plan.
    plan: PathBuf,
}

/// `gsreloc-pack jobs PLAN.json`: how many jobs the plan holds (the size of its job array),
/// read from the plan as `train` and `merge` read it.
pub fn jobs(j: JobsArgs) -> anyhow::Result<()> {
    let plan = Plan::read(&j.plan)?;
    println!("{}", plan.jobs.len());
    Ok(())
}

#[derive(Parser)]
pub struct MergeArgs {
    /// The plan the shards were trained for.
    #[arg(long)]
    plan: PathBuf,
    /// The tile set to write (put in place in one rename).
    #[arg(long)]
    out: PathBuf,
    /// The shards' folders, one per job.
    shards: Vec<PathBuf>,
}

/// The shards in job order, each checked: of this plan, every job once, its Gaussians
/// whole.
fn gather(
    plan: &Plan,
    plan_path: &Path,
    dirs: &[PathBuf],
) -> anyhow::Result<Vec<(PathBuf, ShardInfo)>> {
    let mut by_job: Vec<Option<(PathBuf, ShardInfo)>> =
        (0..plan.jobs.len()).map(|_| None).collect();
    for dir in dirs {
        let info = ShardInfo::read(dir)?;
        anyhow::ensure!(
            info.plan == plan.id,
            "{}: a shard of plan {}, not of {} (plan {})",
            dir.display(),
            info.plan,
            plan_path.display(),
            plan.id
        );
        let job = plan.job(info.job, plan_path)?;
        anyhow::ensure!(
            job.stretch == info.stretch,
            "{}: job {} of stretch {}, the plan's is stretch {}",
            dir.display(),
            info.job,
            info.stretch,
            job.stretch
        );
        if let Some((other, _)) = &by_job[info.job] {
            anyhow::bail!(
                "{} and {} are both job {}: give one shard per job",
                other.display(),
                dir.display(),
                info.job
            );
        }
        let j = info.job;
        by_job[j] = Some((dir.clone(), info));
    }
    let missing: Vec<String> = by_job
        .iter()
        .enumerate()
        .filter(|(_, s)| s.is_none())
        .map(|(i, _)| format!("job {i}"))
        .collect();
    anyhow::ensure!(
        missing.is_empty(),
        "no shard for {} of {} (`gsreloc-pack train --plan {} --job I`)",
        missing.join(", "),
        plan_path.display(),
        plan_path.display()
    );
    Ok(by_job.into_iter().flatten().collect())
}

fn read_gaussians(dir: &Path, info: &ShardInfo) -> anyhow::Result<Vec<Gaussian>> {
    let path = dir.join(GAUSSIANS_FILE);
    let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
    let expected = info.gaussians * std::mem::size_of::<Gaussian>();
    anyhow::ensure!(
        bytes.len() == expected,
        "{}: {} bytes, its shard record says {} Gaussians ({expected} bytes)",
        path.display(),
        bytes.len(),
        info.gaussians
    );
    let sum = hex(&Sha256::digest(&bytes));
    anyhow::ensure!(
        sum == info.sha256,
        "{}: SHA-256 {sum}, its shard record says {}: the file changed; train the job again",
        path.display(),
        info.sha256
    );
    Ok(bytemuck::pod_collect_to_vec(&bytes))
}

/// `gsreloc-pack merge --plan PLAN.json --out DIR SHARD...`: the tile set of every job's
/// shard, then the held-out frames scored, as the one-process bake does.
pub fn merge(m: MergeArgs) -> anyhow::Result<()> {
    let plan = Plan::read(&m.plan)?;
    let signing_key = read_signing_key(&plan.args)?;
    let shards = gather(&plan, &m.plan, &m.shards)?;
    let mut jobs = Vec::new();
    println!("plan {}: {} shards", plan.id, shards.len());
    for (dir, info) in &shards {
        println!(
            "  job {} ({}): stretch {}, {} Gaussians; {:.1} s (point cloud {:.1} s, initialisation {:.1} s, training {:.1} s)",
            info.job,
            dir.display(),
            info.stretch,
            info.gaussians,
            info.total_s,
            info.cloud_s,
            info.init_s,
            info.passes.iter().flatten().map(|p| p.seconds).sum::<f64>()
        );
        jobs.push(super::Trained {
            stretch: info.stretch,
            gaussians: read_gaussians(dir, info)?,
            coarse: info.passes[0].as_ref().map(PassInfo::report),
            fine: info.passes[1].as_ref().map(PassInfo::report),
        });
    }
    // The jobs ran side by side: the slowest one's start is the bake's.
    let slowest = |f: fn(&ShardInfo) -> f64| shards.iter().map(|(_, s)| f(s)).fold(0.0, f64::max);
    let start_s = [slowest(|s| s.cloud_s), slowest(|s| s.init_s)];
    let drive = Drive::open(&plan.args)?;
    let gpu = Gpu::new(&GpuConfig::default())?;
    write_map(
        &gpu,
        &plan.args,
        &m.out,
        &drive,
        &jobs,
        start_s,
        signing_key.as_ref(),
    )
}

#[derive(Parser)]
pub struct CompareArgs {
    a: PathBuf,
    b: PathBuf,
}

/// How far apart two trainings of one bake may be, per parameter group: the bound on the
/// difference that 99.9% of the Gaussians keep, and the bound on the largest. The backward
/// pass adds gradients with float atomics in the order the GPU's threads run, so two runs
/// of one bake on one machine differ: on the small town (30 + 10 iterations) about 28% of
/// the Gaussians, with 99.9th percentiles of 1.9e-6 m in a mean, 3.2e-4 in a log-scale,
/// 2.1e-3 in a quaternion's component, 2.3e-5 in a colour and 3.2e-4 in an opacity logit,
/// and heavy tails (largest 1.3e-4 m, 0.05, 0.017, 5.7e-4, 6.7e-3; other pairs of runs up
/// to ten times that). A bake that trained a stretch otherwise (another seed, other
/// frames, other margins) moves most Gaussians by far more. The count and the order must
/// be exact.
const TOLERANCE: [Tolerance; 5] = [
    Tolerance::new("mean (m)", 3, 5e-5, 5e-3),
    Tolerance::new("log-scale", 3, 5e-3, 0.5),
    Tolerance::new("rotation", 4, 2e-2, 0.5),
    Tolerance::new("colour", 3, 1e-3, 0.1),
    Tolerance::new("opacity logit", 1, 5e-3, 0.5),
];

struct Tolerance {
    name: &'static str,
    params: usize,
    p999: f32,
    max: f32,
}

impl Tolerance {
    const fn new(name: &'static str, params: usize, p999: f32, max: f32) -> Tolerance {
        Tolerance {
            name,
            params,
            p999,
            max,
        }
    }
}

/// `gsreloc-pack compare A B`: two tile sets Gaussian by Gaussian against [`TOLERANCE`];
/// exits non-zero beyond it.
pub fn compare(c: CompareArgs) -> anyhow::Result<()> {
    let read = |p: &Path| -> anyhow::Result<Vec<Gaussian>> {
        let set = TileSet::open(p).with_context(|| format!("opening {}", p.display()))?;
        Ok(set.read_all()?)
    };
    let (a, b) = (read(&c.a)?, read(&c.b)?);
    anyhow::ensure!(
        a.len() == b.len(),
        "{} has {} Gaussians, {} has {}",
        c.a.display(),
        a.len(),
        c.b.display(),
        b.len()
    );
    let same = a.iter().zip(&b).filter(|(x, y)| x == y).count();
    println!(
        "{} Gaussians each, {same} ({:.1}%) bit for bit the same",
        a.len(),
        100.0 * same as f64 / a.len().max(1) as f64
    );
    let mut over = Vec::new();
    for (t, d) in TOLERANCE.iter().zip(differences(&a, &b)) {
        let (p999, max) = (percentile(&d, 0.999), d.last().copied().unwrap_or(0.0));
        println!(
            "{}: 99.9% within {p999:.2e} (tolerance {:.0e}), largest {max:.2e} (tolerance {:.0e})",
            t.name, t.p999, t.max
        );
        if p999 > t.p999 || max > t.max {
            over.push(t.name);
        }
    }
    anyhow::ensure!(over.is_empty(), "beyond the tolerance: {}", over.join(", "));
    println!("within the tolerance, in the same order");
    Ok(())
}

/// Per parameter group of [`TOLERANCE`], each Gaussian's largest absolute difference,
/// sorted.
fn differences(a: &[Gaussian], b: &[Gaussian]) -> [Vec<f32>; 5] {
    let mut d: [Vec<f32>; 5] = Default::default();
    for (x, y) in a.iter().zip(b) {
        let (px, py) = (x.to_params(), y.to_params());
        let mut k = 0;
        for (dg, t) in d.iter_mut().zip(&TOLERANCE) {
            let w = (k..k + t.params)
                .map(|j| (px[j] - py[j]).abs() as f32)
                .fold(0.0, f32::max);
            dg.push(w);
            k += t.params;
        }
    }
    for dg in &mut d {
        dg.sort_by(f32::total_cmp);
    }
    d
}

/// The `q` quantile of sorted values (0 for none).
fn percentile(sorted: &[f32], q: f64) -> f32 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q).floor() as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_job_index_comes_from_the_flag_or_the_scheduler() {
        assert_eq!(job_index(Some(3)).unwrap(), 3);
        // The scheduler's variables are read only without --job; one test sets them, in turn.
        std::env::set_var("JOB_COMPLETION_INDEX", "2");
        assert_eq!(job_index(None).unwrap(), 2);
        std::env::set_var("SLURM_ARRAY_TASK_ID", "x");
        let e = job_index(None).unwrap_err().to_string();
        assert!(
            e.contains("SLURM_ARRAY_TASK_ID") && e.contains("\"x\""),
            "{e}"
        );
        std::env::set_var("SLURM_ARRAY_TASK_ID", "1");
        assert_eq!(job_index(None).unwrap(), 1);
        std::env::remove_var("SLURM_ARRAY_TASK_ID");
        std::env::remove_var("JOB_COMPLETION_INDEX");
        assert!(job_index(None).is_err());
    }

    #[test]
    fn the_largest_difference_is_per_parameter() {
        let g = Gaussian {
            mean: [1.0, 2.0, 3.0],
            log_scale: [-2.0; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
            colour: [0.5; 3],
            opacity_logit: 0.0,
        };
        let mut h = g;
        h.mean[2] += 0.25;
        h.opacity_logit = -0.5;
        let d = differences(&[g, g], &[g, h]);
        let largest: Vec<f32> = d.iter().map(|v| *v.last().unwrap()).collect();
        assert_eq!(largest, [0.25, 0.0, 0.0, 0.0, 0.5]);
        assert_eq!(d[0], [0.0, 0.25]);
        assert_eq!(percentile(&d[0], 0.5), 0.0);
        assert_eq!(percentile(&d[0], 1.0), 0.25);
    }
}
