//! The `gsreloc` command line.

mod cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "gsreloc",
    version,
    about = "Visual relocalization and tracking on 3D Gaussian Splatting maps, on Vulkan compute"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The chosen device, its limits and the engine's arena.
    Info(cmd::info::InfoArgs),
    /// Colour, depth and alpha images of a PLY map from one pose.
    Render(cmd::render::RenderArgs),
    /// Small end-to-end demonstrations of the kernels on real images.
    #[command(subcommand)]
    Demo(cmd::demo::DemoCommand),
    /// Evaluations: the paper's tables on any dataset.
    #[command(subcommand)]
    Eval(cmd::eval::EvalCommand),
    /// The camera pose of one image in a map, from a coarse prior.
    Localize(cmd::localize::LocalizeArgs),
    /// The tracking daemon: frames from a source, poses to sinks, within deadlines.
    Track(cmd::track::TrackArgs),
    /// Benchmarks: GPU kernels against their CPU reference, measured in one run.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
    /// A key pair for signing maps (PREFIX.key, PREFIX.pub).
    Keygen(cmd::keys::KeygenArgs),
    /// Signs a tile set: an ed25519 signature over the SHA-256 of every file in it.
    Sign(cmd::keys::SignArgs),
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("GSRELOC_LOG").unwrap_or_else(|_| {
                tracing_subscriber::EnvFilter::new("warn,gsreloc::daemon=info")
            }),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Track(_)) {
        gsreloc::progress::end_quietly_on_closed_pipe();
    }
    let result = match cli.command {
        Command::Info(args) => cmd::info::run(&args),
        Command::Render(args) => cmd::render::run(&args),
        Command::Demo(c) => cmd::demo::run(&c),
        Command::Bench(c) => cmd::bench::run(&c),
        Command::Localize(args) => cmd::localize::run(&args),
        Command::Track(args) => cmd::track::run(&args),
        Command::Eval(c) => cmd::eval::run(&c),
        Command::Keygen(args) => cmd::keys::keygen(&args),
        Command::Sign(args) => cmd::keys::sign(&args),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
