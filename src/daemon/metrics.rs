//! What the frame loop counts: latency percentiles from a fixed log-spaced histogram (no
//! allocation per frame, about 1% resolution), drops, misses and statuses; and the
//! process's resident memory.

use serde::Serialize;

use super::TrackStatus;

/// Buckets from 10 µs to 1000 s, log-spaced.
const BUCKETS: usize = 2048;
const LO_S: f64 = 1e-5;
const HI_S: f64 = 1e3;

pub struct LatencyHistogram {
    counts: Box<[u32; BUCKETS]>,
    total: u64,
    max_s: f64,
}

impl Default for LatencyHistogram {
    fn default() -> Self {
        LatencyHistogram {
            counts: Box::new([0; BUCKETS]),
            total: 0,
            max_s: 0.0,
        }
    }
}

impl LatencyHistogram {
    fn bucket(s: f64) -> usize {
        let f = (s.max(LO_S) / LO_S).ln() / (HI_S / LO_S).ln();
        ((f * BUCKETS as f64) as usize).min(BUCKETS - 1)
    }

    /// The upper edge of bucket `b`, seconds.
    fn edge(b: usize) -> f64 {
        LO_S * (HI_S / LO_S).powf((b + 1) as f64 / BUCKETS as f64)
    }

    pub fn record(&mut self, seconds: f64) {
        self.counts[Self::bucket(seconds)] += 1;
        self.total += 1;
        self.max_s = self.max_s.max(seconds);
    }

    pub fn count(&self) -> u64 {
        self.total
    }

    /// The `q`-quantile (0..1) in seconds: the upper edge of its bucket, at most the largest
    /// latency seen. NaN when nothing was recorded.
    pub fn quantile(&self, q: f64) -> f64 {
        if self.total == 0 {
            return f64::NAN;
        }
        let rank = ((q * self.total as f64).ceil() as u64).clamp(1, self.total);
        let mut seen = 0u64;
        for (b, &c) in self.counts.iter().enumerate() {
            seen += c as u64;
            if seen >= rank {
                return Self::edge(b).min(self.max_s);
            }
        }
        self.max_s
    }
}

/// What the loop counts, in the metrics and in their summary alike.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Counts {
    pub frames_received: u64,
    pub dropped: u64,
    pub rejected: u64,
    pub deadline_misses: u64,
    pub tracking: u64,
    pub relocalizing: u64,
    /// Frames whose measurement failed or was refused, the pose the filter's prediction.
    pub coasting: u64,
    pub lost: u64,
    /// Outputs the publisher could not take in time (its queue was full).
    pub unpublished: u64,
    pub submap_swaps: u64,
    /// Submaps made ready but not swapped in (a voxel's CRC, a truncated file): the tracker
    /// stayed on its current one.
    pub submap_failures: u64,
    /// SIGHUP reloads of the map, and those refused (the old map kept).
    pub map_reloads: u64,
    pub map_reloads_refused: u64,
    /// Keyframes made between frames, and renders on the frames' own paths.
    pub keyframes: u64,
    pub live_renders: u64,
}

#[derive(Default)]
pub struct Metrics {
    pub latency: LatencyHistogram,
    /// The tracker's own time per frame (the live path).
    pub live: LatencyHistogram,
    pub counts: Counts,
    /// Seconds spent making keyframes between frames.
    pub keyframe_s: f64,
}

/// A snapshot for logs and the exit summary.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    #[serde(flatten)]
    pub counts: Counts,
    pub frames_processed: u64,
    pub latency_ms_p50: f64,
    pub latency_ms_p95: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    pub live_ms_p50: f64,
    pub live_ms_p95: f64,
    pub live_ms_max: f64,
    /// Keyframe work between frames: its total and mean time.
    pub keyframe_s_total: f64,
    pub keyframe_ms_mean: f64,
    /// Renders per processed frame: on the frames' own paths, and with the keyframes.
    pub live_renders_per_frame: f64,
    pub renders_per_frame: f64,
}

impl Metrics {
    pub fn count_status(&mut self, s: TrackStatus) {
        let c = &mut self.counts;
        match s {
            TrackStatus::Tracking => c.tracking += 1,
            TrackStatus::Relocalizing => c.relocalizing += 1,
            TrackStatus::Coasting => c.coasting += 1,
            TrackStatus::Lost => c.lost += 1,
            TrackStatus::Rejected => c.rejected += 1,
        }
    }

    pub fn summary(&self) -> Summary {
        let ms = |q: f64| self.latency.quantile(q) * 1e3;
        let live = |q: f64| self.live.quantile(q) * 1e3;
        let frames = self.latency.count().max(1) as f64;
        let c = &self.counts;
        Summary {
            counts: self.counts,
            frames_processed: self.latency.count(),
            latency_ms_p50: ms(0.5),
            latency_ms_p95: ms(0.95),
            latency_ms_p99: ms(0.99),
            latency_ms_max: self.latency.max_s * 1e3,
            live_ms_p50: live(0.5),
            live_ms_p95: live(0.95),
            live_ms_max: self.live.max_s * 1e3,
            keyframe_s_total: self.keyframe_s,
            keyframe_ms_mean: self.keyframe_s * 1e3 / c.keyframes.max(1) as f64,
            live_renders_per_frame: c.live_renders as f64 / frames,
            renders_per_frame: (c.live_renders + c.keyframes) as f64 / frames,
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "frames {} received, {} processed, {} dropped, {} rejected; {} deadline misses; \
             tracking {}, relocalizing {}, coasting {}, lost {}; latency p50 {:.1} ms, p95 {:.1} ms, p99 {:.1} ms, max {:.1} ms; \
             live path p50 {:.1} ms, p95 {:.1} ms; {} keyframes, {:.1} s ({:.0} ms each); \
             renders a frame {:.2} live, {:.2} with the keyframes; submaps {} swapped in, {} \
             refused; map reloads {}, {} refused",
            self.counts.frames_received,
            self.frames_processed,
            self.counts.dropped,
            self.counts.rejected,
            self.counts.deadline_misses,
            self.counts.tracking,
            self.counts.relocalizing,
            self.counts.coasting,
            self.counts.lost,
            self.latency_ms_p50,
            self.latency_ms_p95,
            self.latency_ms_p99,
            self.latency_ms_max,
            self.live_ms_p50,
            self.live_ms_p95,
            self.counts.keyframes,
            self.keyframe_s_total,
            self.keyframe_ms_mean,
            self.live_renders_per_frame,
            self.renders_per_frame,
            self.counts.submap_swaps,
            self.counts.submap_failures,
            self.counts.map_reloads,
            self.counts.map_reloads_refused
        )
    }
}

/// The process's resident memory (VmRSS), KiB; 0 where `/proc/self/status` does not say.
pub fn resident_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_a_uniform_spread_within_one_percent() {
        let mut h = LatencyHistogram::default();
        for i in 1..=1000 {
            h.record(i as f64 * 1e-3);
        }
        for (q, want) in [(0.5, 0.5), (0.95, 0.95), (0.99, 0.99)] {
            let got = h.quantile(q);
            assert!(
                (got - want).abs() / want < 0.01,
                "q{q}: {got} against {want}"
            );
        }
        assert_eq!(h.quantile(1.0), 1.0);
        assert!(LatencyHistogram::default().quantile(0.5).is_nan());
    }
}
