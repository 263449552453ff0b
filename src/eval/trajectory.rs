//! Trajectory error as evo computes it, so that our numbers and evo's agree to the last digit:
//! poses are associated by timestamp (closest within `max_dt`, as `evo.core.sync`), the
//! absolute error is the distance between associated positions (APE, translation part, no
//! alignment) and the relative error compares consecutive associated steps,
//! `|| trans( (Q_i⁻¹ Q_j)⁻¹ (P_i⁻¹ P_j) ) ||` with Q the ground truth and P the estimate
//! (Sturm et al. 2012, evo's default `evo_rpe` with delta 1 frame).

use serde::Serialize;

use crate::data::tum::Stamped;

/// evo's statistics of an error array (std is the population standard deviation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ErrorStats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
    pub sse: f64,
    pub count: usize,
}

impl ErrorStats {
    /// `None` for an empty array: there is no error to speak of, not a zero one.
    pub fn of(errors: &[f64]) -> Option<ErrorStats> {
        if errors.is_empty() {
            return None;
        }
        let n = errors.len() as f64;
        let sse: f64 = errors.iter().map(|e| e * e).sum();
        let mean = errors.iter().sum::<f64>() / n;
        let var = errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / n;
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let mid = sorted.len() / 2;
        let median = if sorted.len() % 2 == 0 {
            0.5 * (sorted[mid - 1] + sorted[mid])
        } else {
            sorted[mid]
        };
        Some(ErrorStats {
            rmse: (sse / n).sqrt(),
            mean,
            median,
            std: var.sqrt(),
            min: sorted[0],
            max: sorted[sorted.len() - 1],
            sse,
            count: errors.len(),
        })
    }
}

/// Pairs of (ground truth, estimate) matched by timestamp as evo's `associate_trajectories`
/// (nearest time, default 0.01 s): each pose of the shorter trajectory (the estimate when both
/// are as long) takes the closest pose of the other within `max_dt`, the earlier on a tie.
pub fn associate(gt: &[Stamped], est: &[Stamped], max_dt: f64) -> Vec<(Stamped, Stamped)> {
    let est_longer = est.len() > gt.len();
    let (short, long) = if est_longer { (gt, est) } else { (est, gt) };
    let sorted = is_sorted(long);
    let mut out = Vec::with_capacity(short.len());
    for s in short {
        if let Some(l) = nearest_within(long, sorted, s.timestamp, max_dt) {
            out.push(if est_longer { (*s, *l) } else { (*l, *s) });
        }
    }
    out
}

/// The pose of `poses` closest to `t` (the earlier on a tie), if within `max_dt`: as
/// [`associate`] pairs a pose.
pub fn nearest(poses: &[Stamped], t: f64, max_dt: f64) -> Option<&Stamped> {
    nearest_within(poses, is_sorted(poses), t, max_dt)
}

fn is_sorted(poses: &[Stamped]) -> bool {
    poses.windows(2).all(|w| w[0].timestamp <= w[1].timestamp)
}

fn nearest_within(poses: &[Stamped], sorted: bool, t: f64, max_dt: f64) -> Option<&Stamped> {
    let nearest = if sorted {
        nearest_sorted(poses, t)
    } else {
        poses
            .iter()
            .map(|l| (l, (l.timestamp - t).abs()))
            .reduce(|a, b| if b.1 < a.1 { b } else { a })
    };
    nearest.filter(|n| n.1 <= max_dt).map(|n| n.0)
}

/// The pose of time-sorted `poses` closest to `t` (the earlier on a tie), by bisection.
fn nearest_sorted(poses: &[Stamped], t: f64) -> Option<(&Stamped, f64)> {
    let i = poses.partition_point(|p| p.timestamp <= t);
    let before = i.checked_sub(1).map(|k| &poses[k]);
    let after = poses.get(i);
    let gap = |p: &Stamped| (p.timestamp - t).abs();
    match (before, after) {
        (Some(b), Some(a)) if gap(a) < gap(b) => Some((a, gap(a))),
        (Some(b), _) => Some((b, gap(b))),
        (None, a) => a.map(|a| (a, gap(a))),
    }
}

/// Per-pose absolute translation errors, metres.
pub fn ape_errors(pairs: &[(Stamped, Stamped)]) -> Vec<f64> {
    pairs
        .iter()
        .map(|(g, e)| (g.pose.centre() - e.pose.centre()).norm())
        .collect()
}

/// Per-step relative translation errors between consecutive associated poses, metres.
pub fn rpe_errors(pairs: &[(Stamped, Stamped)]) -> Vec<f64> {
    pairs
        .windows(2)
        .map(|w| {
            let q = w[0].0.pose.0.inverse().compose(&w[1].0.pose.0);
            let p = w[0].1.pose.0.inverse().compose(&w[1].1.pose.0);
            q.inverse().compose(&p).translation().norm()
        })
        .collect()
}

/// The paper's Table II: APE and RPE statistics of one run.
#[derive(Debug, Clone, Serialize)]
pub struct LiveTable {
    pub associated: usize,
    pub ground_truth: usize,
    pub estimated: usize,
    pub ape: ErrorStats,
    pub rpe: Option<ErrorStats>,
}

#[derive(Debug, thiserror::Error)]
pub enum TrajectoryError {
    #[error("no estimated pose lies within {max_dt} s of a ground-truth timestamp ({gt} ground-truth, {est} estimated poses)")]
    NothingAssociated { max_dt: f64, gt: usize, est: usize },
}

pub fn live_table(
    gt: &[Stamped],
    est: &[Stamped],
    max_dt: f64,
) -> Result<LiveTable, TrajectoryError> {
    let pairs = associate(gt, est, max_dt);
    let ape = ErrorStats::of(&ape_errors(&pairs)).ok_or(TrajectoryError::NothingAssociated {
        max_dt,
        gt: gt.len(),
        est: est.len(),
    })?;
    Ok(LiveTable {
        associated: pairs.len(),
        ground_truth: gt.len(),
        estimated: est.len(),
        ape,
        rpe: ErrorStats::of(&rpe_errors(&pairs)),
    })
}

impl std::fmt::Display for LiveTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} of {} estimated poses associated with {} ground-truth poses",
            self.associated, self.estimated, self.ground_truth
        )?;
        writeln!(
            f,
            "{:<10}{:>10}{:>10}{:>10}{:>10}{:>10}{:>10}{:>10}",
            "metric (m)", "RMSE", "mean", "median", "std", "min", "max", "SSE"
        )?;
        let mut row = |name: &str, s: &ErrorStats| {
            writeln!(
                f,
                "{:<10}{:>10.4}{:>10.4}{:>10.4}{:>10.4}{:>10.4}{:>10.4}{:>10.4}",
                name, s.rmse, s.mean, s.median, s.std, s.min, s.max, s.sse
            )
        };
        row("APE", &self.ape)?;
        match &self.rpe {
            Some(r) => row("RPE", r),
            None => writeln!(f, "RPE       (fewer than two associated poses)"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::{CameraToWorld, Se3};
    use nalgebra::{Matrix3, Vector3};

    fn at(t: f64, x: f64, y: f64) -> Stamped {
        Stamped {
            timestamp: t,
            pose: CameraToWorld(Se3::from_rt(Matrix3::identity(), Vector3::new(x, y, 0.0))),
        }
    }

    #[test]
    fn statistics_of_a_known_array() {
        let s = ErrorStats::of(&[3.0, 1.0, 2.0, 4.0]).unwrap();
        assert_eq!(s.median, 2.5);
        assert_eq!(s.sse, 30.0);
        assert!((s.rmse - 7.5f64.sqrt()).abs() < 1e-12);
        assert!((s.std - 1.25f64.sqrt()).abs() < 1e-12);
        assert_eq!((s.min, s.max, s.count), (1.0, 4.0, 4));
        assert!(ErrorStats::of(&[]).is_none());
    }

    #[test]
    fn a_constant_offset_has_ape_but_no_rpe() {
        let gt: Vec<_> = (0..10).map(|i| at(i as f64 * 0.1, i as f64, 0.0)).collect();
        let est: Vec<_> = (0..10)
            .map(|i| at(i as f64 * 0.1 + 0.002, i as f64, 0.3))
            .collect();
        let t = live_table(&gt, &est, 0.01).unwrap();
        assert_eq!(t.associated, 10);
        assert!((t.ape.rmse - 0.3).abs() < 1e-12);
        assert!(t.rpe.unwrap().max < 1e-12);
    }

    #[test]
    fn poses_far_in_time_are_not_associated() {
        let gt = vec![at(0.0, 0.0, 0.0), at(1.0, 1.0, 0.0)];
        let est = vec![at(0.5, 0.0, 0.0)];
        assert!(matches!(
            live_table(&gt, &est, 0.01),
            Err(TrajectoryError::NothingAssociated { .. })
        ));
    }
}
