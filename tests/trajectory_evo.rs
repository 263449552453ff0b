//! APE and RPE against evo's own tools on the same TUM files. evo is installed by
//! tools/setup.sh; a machine without it fails this test rather than skipping it, because the
//! agreement is what the test is for.

use std::path::Path;
use std::process::Command;

use gsreloc::data::tum::{self, Stamped};
use gsreloc::eval::trajectory::{live_table, ErrorStats};
use gsreloc::geom::{CameraToWorld, Se3};
use gsreloc::scratch::ScratchDir;
use nalgebra::Vector6;
use rand::{Rng, SeedableRng};

/// A curving drive at 10 Hz and a noisy estimate of it that drops some frames and jitters
/// its timestamps by less than evo's association window.
fn trajectories() -> (Vec<Stamped>, Vec<Stamped>) {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
    let mut gt = Vec::new();
    let mut est = Vec::new();
    for i in 0..300 {
        let t = 1_000.0 + i as f64 * 0.1;
        let s = i as f64 * 0.05;
        let xi = Vector6::new(
            8.0 * s,
            3.0 * s.sin(),
            0.2 * s.cos(),
            0.05 * s,
            0.02,
            0.4 * s,
        );
        let pose = Se3::exp(&xi);
        gt.push(Stamped {
            timestamp: t,
            pose: CameraToWorld(pose),
        });
        if rng.random::<f64>() < 0.15 {
            continue;
        }
        let noise = Vector6::from_fn(|k, _| {
            let scale = if k < 3 { 0.05 } else { 0.01 };
            rng.random_range(-scale..scale)
        });
        est.push(Stamped {
            timestamp: t + rng.random_range(-0.004..0.004),
            pose: CameraToWorld(pose.compose(&Se3::exp(&noise))),
        });
    }
    (gt, est)
}

fn evo_stats(tool: &str, gt: &Path, est: &Path, dir: &Path) -> serde_json::Value {
    let zip = dir.join(format!("{tool}.zip"));
    let _ = std::fs::remove_file(&zip);
    let out = Command::new(tool)
        .arg("tum")
        .arg(gt)
        .arg(est)
        .arg("--save_results")
        .arg(&zip)
        .arg("--no_warnings")
        .output()
        .unwrap_or_else(|e| panic!("{tool} did not run ({e}); tools/setup.sh installs evo"));
    assert!(
        out.status.success(),
        "{tool} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json = Command::new("python3")
        .arg("-c")
        .arg("import sys, zipfile; print(zipfile.ZipFile(sys.argv[1]).read('stats.json').decode())")
        .arg(&zip)
        .output()
        .expect("python3 reads evo's results");
    serde_json::from_slice(&json.stdout).expect("evo's stats.json")
}

fn assert_same(name: &str, ours: &ErrorStats, evo: &serde_json::Value) {
    let pairs = [
        ("rmse", ours.rmse),
        ("mean", ours.mean),
        ("median", ours.median),
        ("std", ours.std),
        ("min", ours.min),
        ("max", ours.max),
        ("sse", ours.sse),
    ];
    for (key, v) in pairs {
        let e = evo[key]
            .as_f64()
            .unwrap_or_else(|| panic!("evo gives no {key}"));
        assert!((v - e).abs() <= 1e-6, "{name} {key}: ours {v}, evo {e}");
    }
}

#[test]
fn ape_and_rpe_equal_evo() {
    let dir = ScratchDir::new("evo").unwrap();
    let (gt, est) = trajectories();
    let (gt_path, est_path) = (dir.join("gt.tum"), dir.join("est.tum"));
    tum::write(&gt_path, &gt).unwrap();
    tum::write(&est_path, &est).unwrap();
    // Compare on what both read from disk, not on the in-memory poses.
    let table = live_table(
        &tum::read(&gt_path).unwrap(),
        &tum::read(&est_path).unwrap(),
        0.01,
    )
    .unwrap();
    assert!(table.associated > 200 && table.associated < 300);
    assert!(table.ape.rmse > 0.01, "the noise shows in the APE");
    assert_same(
        "APE",
        &table.ape,
        &evo_stats("evo_ape", &gt_path, &est_path, &dir),
    );
    assert_same(
        "RPE",
        table.rpe.as_ref().unwrap(),
        &evo_stats("evo_rpe", &gt_path, &est_path, &dir),
    );
    std::fs::remove_dir_all(&dir).ok();
}
