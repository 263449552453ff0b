//! `gsreloc eval live`: a tracked trajectory against its ground truth, the paper's Table II
//! (APE and RPE, translation in metres, as evo computes them), a JSON copy of the table and
//! trajectory plots (x, y, z, roll, pitch, yaw against time; and the path from above).

use std::path::PathBuf;

use anyhow::Context;
use gsreloc::data::tum::{self, Stamped};
use gsreloc::eval::plot::{stacked_panels, Series, ESTIMATE, GROUND_TRUTH};
use gsreloc::eval::trajectory::live_table;

#[derive(clap::Args, Debug)]
pub struct LiveArgs {
    /// Ground truth, TUM format.
    #[arg(long)]
    pub gt: PathBuf,
    /// The estimate, TUM format (as `gsreloc track --sink tum:...` writes it).
    #[arg(long)]
    pub est: PathBuf,
    /// Largest timestamp difference for a pair, seconds (evo's default).
    #[arg(long, default_value_t = 0.01)]
    pub max_dt: f64,
    /// Folder for table.json and the plots.
    #[arg(long, default_value = "out/eval_live")]
    pub out: PathBuf,
}

pub fn live(a: &LiveArgs) -> anyhow::Result<()> {
    let gt = tum::read(&a.gt)?;
    let est = tum::read(&a.est)?;
    let table = live_table(&gt, &est, a.max_dt)
        .with_context(|| format!("{} against {}", a.est.display(), a.gt.display()))?;
    print!("{table}");
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;
    let json = a.out.join("table.json");
    std::fs::write(&json, serde_json::to_string_pretty(&table)?)
        .with_context(|| format!("{}: cannot write", json.display()))?;
    let t0 = gt.first().map(|s| s.timestamp).unwrap_or(0.0);
    let png = a.out.join("trajectory_xyz_rpy.png");
    let panels = pose_components(&gt, t0);
    let estp = pose_components(&est, t0);
    let img = stacked_panels(
        900,
        110,
        &panels
            .iter()
            .zip(&estp)
            .map(|(g, e)| {
                vec![
                    Series {
                        points: g,
                        colour: GROUND_TRUTH,
                    },
                    Series {
                        points: e,
                        colour: ESTIMATE,
                    },
                ]
            })
            .collect::<Vec<_>>(),
    );
    img.save(&png)
        .with_context(|| format!("{}: cannot write", png.display()))?;
    println!(
        "wrote {} (panels x, y, z [m], roll, pitch, yaw [deg] against time; black ground truth, blue estimate) and {}",
        png.display(),
        json.display()
    );
    Ok(())
}

/// x, y, z in metres and roll, pitch, yaw in degrees (of the camera-to-world rotation, as
/// evo plots them), each against seconds from `t0`.
fn pose_components(traj: &[Stamped], t0: f64) -> [Vec<(f64, f64)>; 6] {
    let mut out: [Vec<(f64, f64)>; 6] = Default::default();
    for s in traj {
        let t = s.timestamp - t0;
        let c = s.pose.centre();
        let (r, p, y) = s.pose.0 .0.rotation.euler_angles();
        let v = [
            c.x,
            c.y,
            c.z,
            r.to_degrees(),
            p.to_degrees(),
            y.to_degrees(),
        ];
        for (o, v) in out.iter_mut().zip(v) {
            o.push((t, v));
        }
    }
    out
}
