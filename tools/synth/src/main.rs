//! `gsreloc-synth --out <dir> [--preset default|small]`: writes the synthetic town.

use clap::Parser;
use gsreloc_synth::dataset::{write_dataset_frames, SynthConfig, Town};

#[derive(Parser)]
#[command(
    name = "gsreloc-synth",
    about = "Writes a seeded procedural town as a KITTI-360 dataset (images, LiDAR, poses, calibration, semantics)"
)]
struct Args {
    /// The dataset root to write.
    #[arg(long)]
    out: std::path::PathBuf,
    /// `default` (about 350 map + 220 query frames at 1408x376) or `small` (for tests).
    #[arg(long, default_value = "default")]
    preset: String,
    #[arg(long)]
    seed: Option<u64>,
    /// Image scale against 1408x376.
    #[arg(long)]
    scale: Option<f64>,
    /// Render only the frames a-b (say, a stretch of the query drive for a quick demo);
    /// poses and ground truth are written for every frame.
    #[arg(long)]
    frames: Option<String>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut config = match args.preset.as_str() {
        "default" => SynthConfig::default_preset(),
        "small" => SynthConfig::small_preset(),
        other => anyhow::bail!("unknown preset `{other}`: expected `default` or `small`"),
    };
    if let Some(s) = args.seed {
        config.seed = s;
    }
    if let Some(s) = args.scale {
        anyhow::ensure!(
            s > 0.0 && s <= 2.0,
            "--scale {s}: expected a factor in (0, 2]"
        );
        config.scale = s;
    }
    if let Some(t) = args.threads {
        config.threads = t.max(1);
    }
    let town = Town::new(config);
    let only = match &args.frames {
        Some(f) => {
            let (a, b) = f
                .split_once('-')
                .and_then(|(a, b)| {
                    Some((a.trim().parse::<u32>().ok()?, b.trim().parse::<u32>().ok()?))
                })
                .filter(|(a, b)| a <= b)
                .ok_or_else(|| {
                    anyhow::anyhow!("--frames {f:?}: expected a range a-b with a <= b")
                })?;
            Some(a..=b)
        }
        None => None,
    };
    let s = write_dataset_frames(&town, &args.out, true, only)?;
    let (w, h) = town.rig.calibration.image_size;
    println!(
        "wrote {} frames at {w}x{h} to {}",
        s.frames,
        args.out.display()
    );
    for d in &town.drives {
        println!(
            "  {}: {} frames ({})",
            d.name,
            d.frames.len(),
            d.description
        );
    }
    println!(
        "dataset size: {:.1} MiB",
        s.bytes as f64 / (1u64 << 20) as f64
    );
    println!("time: {:.1} s", s.seconds);
    Ok(())
}
