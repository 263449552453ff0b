//! The motion filter's consistency against the truth: the normalised estimation error
//! squared (NEES) of each tracked frame's position and orientation under the covariance it
//! published (`gsreloc track --sink jsonl:-`). Each has 3 degrees of freedom, so a
//! consistent filter averages 3; a mean above the chi-square band says the filter trusts
//! itself too much, below it too little.

use std::path::Path;

use nalgebra::{Isometry3, Matrix6, Quaternion, Translation3, UnitQuaternion};
use serde::Serialize;

use crate::daemon::motion::{chi_square_quantile, nees};
use crate::data::tum::Stamped;
use crate::data::{read_text, DataError, DataResult};
use crate::eval::trajectory::nearest;
use crate::geom::{CameraToWorld, Se3};

/// One tracked frame's pose and its published covariance (world axes, position first).
#[derive(Debug, Clone, Copy)]
pub struct Published {
    pub timestamp: f64,
    pub pose: CameraToWorld,
    pub covariance: Matrix6<f64>,
}

/// The tracked frames (status `tracking`, with a pose and a covariance) of a JSON-lines
/// output; lines that are not an output's (a log line) are skipped, a malformed output is an
/// error naming its line.
pub fn read_published(path: &Path) -> DataResult<Vec<Published>> {
    let text = read_text(path)?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if v["status"] != "tracking" {
            continue;
        }
        let bad = |what: &str| DataError::format(path, format!("line {}: {what}", i + 1));
        let numbers = |key: &str, n: usize| -> DataResult<Vec<f64>> {
            let a = v[key]
                .as_array()
                .filter(|a| a.len() == n)
                .ok_or_else(|| bad(&format!("expected `{key}` with {n} numbers")))?;
            a.iter()
                .map(|x| {
                    x.as_f64()
                        .ok_or_else(|| bad(&format!("`{key}`: not a number")))
                })
                .collect()
        };
        let (t, q, c) = (
            numbers("t", 3)?,
            numbers("q", 4)?,
            numbers("covariance", 36)?,
        );
        let timestamp = v["timestamp"]
            .as_f64()
            .ok_or_else(|| bad("expected a numeric `timestamp`"))?;
        let rotation = UnitQuaternion::from_quaternion(Quaternion::new(q[3], q[0], q[1], q[2]));
        out.push(Published {
            timestamp,
            pose: CameraToWorld(Se3(Isometry3::from_parts(
                Translation3::new(t[0], t[1], t[2]),
                rotation,
            ))),
            covariance: Matrix6::from_row_slice(&c),
        });
    }
    Ok(out)
}

/// One frame's NEES.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct FrameNees {
    pub timestamp: f64,
    pub position: f64,
    pub rotation: f64,
}

/// The NEES over a run.
#[derive(Debug, Clone, Serialize)]
pub struct Consistency {
    pub frames: usize,
    pub position_mean: f64,
    pub rotation_mean: f64,
    /// Where the mean of `frames` consistent 3-degree-of-freedom NEES falls with 95%
    /// probability: the chi-square band of 3 x frames degrees of freedom, over frames.
    pub band: (f64, f64),
    /// The fraction of frames whose own NEES lies in the 95% band of one (0.22 to 9.35).
    pub position_in_band: f64,
    pub rotation_in_band: f64,
    pub per_frame: Vec<FrameNees>,
}

/// The NEES of each published frame with a ground-truth pose within `max_dt` seconds (the
/// nearest, as evo associates them).
pub fn consistency(gt: &[Stamped], published: &[Published], max_dt: f64) -> Option<Consistency> {
    let per_frame: Vec<FrameNees> = published
        .iter()
        .filter_map(|p| {
            let truth = nearest(gt, p.timestamp, max_dt)?;
            let (position, rotation) = nees(&p.pose, &truth.pose, &p.covariance)?;
            Some(FrameNees {
                timestamp: p.timestamp,
                position,
                rotation,
            })
        })
        .collect();
    let n = per_frame.len();
    if n == 0 {
        return None;
    }
    let mean = |f: fn(&FrameNees) -> f64| per_frame.iter().map(f).sum::<f64>() / n as f64;
    let one = (chi_square_quantile(0.025, 3), chi_square_quantile(0.975, 3));
    let in_band = |f: fn(&FrameNees) -> f64| {
        per_frame
            .iter()
            .filter(|x| (one.0..=one.1).contains(&f(x)))
            .count() as f64
            / n as f64
    };
    Some(Consistency {
        frames: n,
        position_mean: mean(|x| x.position),
        rotation_mean: mean(|x| x.rotation),
        band: (
            chi_square_quantile(0.025, 3 * n) / n as f64,
            chi_square_quantile(0.975, 3 * n) / n as f64,
        ),
        position_in_band: in_band(|x| x.position),
        rotation_in_band: in_band(|x| x.rotation),
        per_frame,
    })
}

impl std::fmt::Display for Consistency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "filter consistency over {} tracked frames (NEES, 3 degrees of freedom each; a \
             consistent filter averages 3, its mean within [{:.2}, {:.2}] with 95% probability)",
            self.frames, self.band.0, self.band.1
        )?;
        writeln!(
            f,
            "NEES position mean {:.2} ({:.0}% of frames in one frame's 95% band), rotation mean \
             {:.2} ({:.0}%)",
            self.position_mean,
            100.0 * self.position_in_band,
            self.rotation_mean,
            100.0 * self.rotation_in_band
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::daemon::motion::PoseCovariance;
    use nalgebra::{Vector3, Vector6};
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};

    #[test]
    fn errors_drawn_from_the_published_covariance_average_three() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(2);
        let cov = PoseCovariance::from_fn(|i, j| {
            let d = [4e-4, 9e-4, 1e-4, 1e-6, 4e-6, 1e-6][i];
            if i == j {
                d
            } else if (i, j) == (0, 1) || (i, j) == (1, 0) {
                3e-4
            } else {
                0.0
            }
        });
        let l = cov.cholesky().unwrap().l();
        let (mut gt, mut published) = (Vec::new(), Vec::new());
        for k in 0..400 {
            let truth = CameraToWorld(Se3::exp(&Vector6::new(k as f64, 2.0, 1.6, 0.0, 0.1, 0.3)));
            let e = l * Vector6::from_fn(|_, _| StandardNormal.sample(&mut rng));
            // The estimate is off by e: its position in world axes, its rotation about them.
            let rot = Se3::exp(&Vector6::new(0.0, 0.0, 0.0, e[3], e[4], e[5]));
            let est = CameraToWorld(Se3::from_rt(
                rot.rotation().transpose() * truth.0.rotation(),
                truth.centre() - Vector3::new(e[0], e[1], e[2]),
            ));
            gt.push(Stamped {
                timestamp: k as f64 * 0.1,
                pose: truth,
            });
            published.push(Published {
                timestamp: k as f64 * 0.1,
                pose: est,
                covariance: cov,
            });
        }
        let c = consistency(&gt, &published, 0.01).unwrap();
        assert_eq!(c.frames, 400);
        assert!(
            (c.band.0..=c.band.1).contains(&c.position_mean),
            "{} outside {:?}",
            c.position_mean,
            c.band
        );
        assert!((c.band.0..=c.band.1).contains(&c.rotation_mean), "{c}");
        // Claiming a quarter of the spread shows as 4 times the NEES.
        let tight: Vec<Published> = published
            .iter()
            .map(|p| Published {
                covariance: p.covariance / 4.0,
                ..*p
            })
            .collect();
        let t = consistency(&gt, &tight, 0.01).unwrap();
        assert!(t.position_mean > 2.0 * c.band.1, "{t}");
    }
}
