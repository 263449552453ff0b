//! `gsreloc bench ...`: GPU kernels against their CPU reference, in one run, as ratios.

use std::time::Instant;

use gsreloc::loc::ncc::{ncc_cpu, structured_images, GpuNcc};

use super::{open_gpu, ArenaArgs};

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// NCC of one query against a batch of candidates: candidates per second, GPU and CPU.
    Ncc(NccBenchArgs),
}

#[derive(clap::Args, Debug)]
pub struct NccBenchArgs {
    /// Candidates per batch (K).
    #[arg(long, default_value_t = 64)]
    pub candidates: u32,
    #[arg(long, default_value_t = 128)]
    pub width: u32,
    #[arg(long, default_value_t = 128)]
    pub height: u32,
    /// Timed GPU batches.
    #[arg(long, default_value_t = 50)]
    pub repeats: u32,
    /// Timed CPU batches (the reference is slow).
    #[arg(long, default_value_t = 3)]
    pub cpu_repeats: u32,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[command(flatten)]
    pub arena: ArenaArgs,
}

pub fn run(cmd: &BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Ncc(args) => bench_ncc(args),
    }
}

fn bench_ncc(a: &NccBenchArgs) -> anyhow::Result<()> {
    let (gpu, arena) = open_gpu(&a.arena)?;
    println!("device: {} ({})", gpu.info().name, gpu.info().kind);
    println!(
        "workload: {} candidates of {}x{} per batch",
        a.candidates, a.width, a.height
    );
    let query = structured_images(a.seed, a.width, a.height, 1);
    let batch = structured_images(a.seed + 1, a.width, a.height, a.candidates);
    let k = a.candidates as usize;
    let mut gpu_scores = vec![0.0f32; k];
    let mut cpu_scores = vec![0.0f32; k];

    let mut ncc = GpuNcc::new(&gpu, &arena, a.width, a.height, a.candidates)?;
    // Warm-up: uploads the batch and compiles anything the driver defers.
    ncc.score(&query, &batch, &mut gpu_scores)?;

    let start = Instant::now();
    let mut kernel_ns = 0.0;
    for _ in 0..a.repeats {
        if let Some(t) = ncc.score_resident(a.candidates, &mut gpu_scores)? {
            kernel_ns += t.nanoseconds;
        }
    }
    let gpu_resident_s = start.elapsed().as_secs_f64();

    let start = Instant::now();
    for _ in 0..a.repeats {
        ncc.score(&query, &batch, &mut gpu_scores)?;
    }
    let gpu_upload_s = start.elapsed().as_secs_f64();

    let start = Instant::now();
    for _ in 0..a.cpu_repeats {
        ncc_cpu(&query, &batch, &mut cpu_scores);
    }
    let cpu_s = start.elapsed().as_secs_f64();

    let max_diff = gpu_scores
        .iter()
        .zip(&cpu_scores)
        .map(|(g, c)| (g - c).abs())
        .fold(0.0f32, f32::max);
    let per_s = |batches: u32, secs: f64| (batches as f64 * k as f64) / secs.max(1e-12);
    let gpu_rate = per_s(a.repeats, gpu_resident_s);
    let cpu_rate = per_s(a.cpu_repeats, cpu_s);
    println!("max |gpu - cpu| score: {max_diff:.2e}");
    if kernel_ns > 0.0 {
        println!(
            "gpu kernel alone (timestamps): {:.0} candidates/s",
            per_s(a.repeats, kernel_ns * 1e-9)
        );
    }
    println!(
        "gpu with upload of query and batch: {:.0} candidates/s",
        per_s(a.repeats, gpu_upload_s)
    );
    println!(
        "gpu kernel on a resident batch (submit and wait included): {gpu_rate:.0} candidates/s"
    );
    println!("cpu reference: {cpu_rate:.0} candidates/s");
    drop(ncc);
    super::save_pipeline_cache(&gpu);
    println!(
        "ratio gpu/cpu (candidates per second): {:.2}",
        gpu_rate / cpu_rate
    );
    Ok(())
}
