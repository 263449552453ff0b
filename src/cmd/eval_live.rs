//! `gsreloc eval live`: a tracked trajectory against its ground truth, the paper's Table II
//! (APE and RPE, translation in metres, as evo computes them), a JSON copy of the table and
//! trajectory plots (x, y, z, roll, pitch, yaw against time; and the path from above).

use std::path::PathBuf;

use anyhow::Context;
use gsreloc::data::tum::{self, Stamped};
use gsreloc::eval::consistency::{consistency, read_published};
use gsreloc::eval::plot::{self, readable_range, Line, Panel, ESTIMATE, GROUND_TRUTH, HIGHLIGHT};
use gsreloc::eval::trajectory::{ape_errors, associate, live_table};

#[derive(clap::Args, Debug)]
pub struct LiveArgs {
    /// Ground truth, TUM format.
    #[arg(long)]
    pub gt: PathBuf,
    /// The estimate, TUM format (as `gsreloc track --sink tum:...` writes it).
    #[arg(long)]
    pub est: PathBuf,
    /// The tracker's JSON lines (`gsreloc track --sink jsonl:-`): with them the filter's
    /// consistency (NEES of position and rotation under the published covariance) too,
    /// per frame in `nees.csv`.
    #[arg(long)]
    pub poses: Option<PathBuf>,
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
    if let Some(p) = &a.poses {
        let published = read_published(p)?;
        let c = consistency(&gt, &published, a.max_dt).with_context(|| {
            format!(
                "{}: no tracked frame with a covariance and a truth",
                p.display()
            )
        })?;
        print!("{c}");
        let csv = a.out.join("nees.csv");
        let mut text = String::from("timestamp,nees_position,nees_rotation\n");
        for f in &c.per_frame {
            text += &format!("{:.6},{:.4},{:.4}\n", f.timestamp, f.position, f.rotation);
        }
        std::fs::write(&csv, text).with_context(|| format!("{}: cannot write", csv.display()))?;
        let json = a.out.join("nees.json");
        std::fs::write(&json, serde_json::to_string_pretty(&c)?)
            .with_context(|| format!("{}: cannot write", json.display()))?;
    }
    let png = a.out.join("trajectory_xyz_rpy.png");
    let pairs = associate(&gt, &est, a.max_dt);
    trajectory_plot(&png, &gt, &est, &pairs, &table)?;
    println!(
        "wrote {} (the path from above, the error against time, x, y, z [m] and roll, pitch, \
         yaw [deg] against time; truth black, estimate blue) and {}",
        png.display(),
        json.display()
    );
    Ok(())
}

/// The figure of a tracked run: the path from above, the translation error against time,
/// and each of x, y, z, roll, pitch, yaw against time.
fn trajectory_plot(
    png: &std::path::Path,
    gt: &[Stamped],
    est: &[Stamped],
    pairs: &[(Stamped, Stamped)],
    table: &gsreloc::eval::trajectory::LiveTable,
) -> anyhow::Result<()> {
    let t0 = gt.first().map(|s| s.timestamp).unwrap_or(0.0);
    let (g, e) = (pose_components(gt, t0), pose_components(est, t0));
    let path = |traj: &[Stamped]| -> Vec<(f64, f64)> {
        traj.iter()
            .map(|s| (s.pose.centre().x, s.pose.centre().y))
            .collect()
    };
    let (gpath, epath) = (path(gt), path(est));
    let errors: Vec<(f64, f64)> = pairs
        .iter()
        .zip(ape_errors(pairs))
        .map(|((g, _), err)| (g.timestamp - t0, err))
        .collect();
    let names = ["x", "y", "z", "roll", "pitch", "yaw"];
    let mut list = vec![
        Panel {
            title: "path from above".into(),
            x_label: "x [m]",
            y_label: "y [m]",
            lines: truth_and_estimate(&gpath, &epath),
            y_range: None,
            equal_aspect: true,
        },
        Panel {
            title: format!("translation error (APE RMSE {:.3} m)", table.ape.rmse),
            x_label: "time [s]",
            y_label: "error [m]",
            lines: vec![Line {
                label: "|estimate - truth|",
                points: &errors,
                colour: HIGHLIGHT,
            }],
            // From zero: an error is a length, and a 2 cm floor keeps noise from filling it.
            y_range: Some((0.0, 1.1 * errors.iter().map(|e| e.1).fold(0.02, f64::max))),
            equal_aspect: false,
        },
    ];
    for (i, name) in names.iter().enumerate() {
        // Never narrower than half a metre or two degrees: see `readable_range`.
        let (unit, min_span) = if i < 3 { ("[m]", 0.5) } else { ("[deg]", 2.0) };
        let range = readable_range(&[&g[i], &e[i]], min_span);
        list.push(Panel {
            title: format!("{name} {unit}"),
            x_label: "time [s]",
            y_label: if i < 3 { "metres" } else { "degrees" },
            lines: truth_and_estimate(&g[i], &e[i]),
            y_range: Some(range),
            equal_aspect: false,
        });
    }
    plot::panels(
        png,
        &format!(
            "tracked trajectory against the truth: {} of {} frames with a pose",
            pairs.len(),
            gt.len()
        ),
        2,
        (620, 300),
        &list,
    )?;
    Ok(())
}

fn truth_and_estimate<'a>(truth: &'a [(f64, f64)], estimate: &'a [(f64, f64)]) -> Vec<Line<'a>> {
    vec![
        Line {
            label: "truth",
            points: truth,
            colour: GROUND_TRUTH,
        },
        Line {
            label: "estimate",
            points: estimate,
            colour: ESTIMATE,
        },
    ]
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
        for (k, (o, v)) in out.iter_mut().zip(v).enumerate() {
            // Angles are unwrapped (the nearest turn to the previous value), so that a
            // heading through 180 degrees is a line, not a jump across the panel.
            let v = match (k >= 3, o.last()) {
                (true, Some(&(_, prev))) => v + 360.0 * ((prev - v) / 360.0).round(),
                _ => v,
            };
            o.push((t, v));
        }
    }
    out
}
