//! Where poses go: a TUM trajectory file (what evo reads: only frames with a pose that the
//! tracker stands behind) and JSON lines (every frame, with its status and quality) on stdout
//! or on a UNIX socket that clients connect to.

use std::io::{BufWriter, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::unix::{Listener, SocketAccess};
use super::{TrackOutput, TrackStatus};

#[derive(Debug, Clone, PartialEq)]
pub enum SinkSpec {
    Tum(PathBuf),
    JsonlStdout,
    JsonlSocket(PathBuf),
}

impl std::str::FromStr for SinkSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once(':') {
            Some(("tum", p)) if !p.is_empty() => Ok(SinkSpec::Tum(p.into())),
            Some(("jsonl", "-")) => Ok(SinkSpec::JsonlStdout),
            Some(("jsonl", p)) if !p.is_empty() => Ok(SinkSpec::JsonlSocket(p.into())),
            _ => Err(format!(
                "sink {s:?}: expected tum:<path>, jsonl:- or jsonl:<socket path>"
            )),
        }
    }
}

pub enum Sink {
    Tum {
        path: PathBuf,
        out: BufWriter<std::fs::File>,
    },
    JsonlStdout(std::io::Stdout),
    JsonlSocket {
        /// Removes its socket file when the sink is dropped.
        listener: Listener,
        clients: Vec<UnixStream>,
    },
    /// Every output to a channel: for a process that embeds the daemon.
    Channel(crossbeam::channel::Sender<TrackOutput>),
}

/// One JSON line.
#[derive(Serialize)]
struct Line<'a> {
    seq: u64,
    timestamp: f64,
    status: TrackStatus,
    #[serde(skip_serializing_if = "str::is_empty")]
    reason: &'a str,
    /// Camera-to-world translation (metres) and rotation quaternion x, y, z, w.
    #[serde(skip_serializing_if = "Option::is_none")]
    t: Option<[f64; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    q: Option<[f64; 4]>,
    inliers: usize,
    matches: usize,
    ncc: Option<f32>,
    iterations: u32,
    /// Metres along the camera's x, y, z (see `TrackOutput::position_spread_m`).
    #[serde(skip_serializing_if = "Option::is_none")]
    position_spread_m: Option<[f64; 3]>,
    /// The pose's 6x6 covariance, row-major: position x, y, z in world axes (m), then rotation
    /// about the world's x, y, z (rad), as `geometry_msgs/PoseWithCovariance.covariance`.
    #[serde(skip_serializing_if = "Option::is_none")]
    covariance: Option<Vec<f64>>,
    level: usize,
    /// Renders on the frame's own path.
    renders: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    keyframe: Option<crate::loc::keyframe::KeyframeUse>,
    latency_ms: f64,
    live_ms: f64,
    deadline_missed: bool,
}

fn io_error(path: &Path, e: std::io::Error) -> String {
    format!("{}: {e}", path.display())
}

impl Sink {
    /// Opens a sink; a socket sink is made with `access` (see [`Listener::bind`]).
    pub fn open(spec: &SinkSpec, access: &SocketAccess) -> Result<Sink, String> {
        Ok(match spec {
            SinkSpec::Tum(path) => {
                crate::data::tum::check_replaceable(path).map_err(|e| e.to_string())?;
                let f = std::fs::File::create(path).map_err(|e| io_error(path, e))?;
                let mut out = BufWriter::new(f);
                writeln!(out, "{}", crate::data::tum::HEADER).map_err(|e| io_error(path, e))?;
                Sink::Tum {
                    path: path.clone(),
                    out,
                }
            }
            SinkSpec::JsonlStdout => Sink::JsonlStdout(std::io::stdout()),
            SinkSpec::JsonlSocket(path) => Sink::JsonlSocket {
                listener: Listener::bind(path, access)?,
                clients: Vec::new(),
            },
        })
    }

    /// Writes one output. A client that went away is dropped; a file that cannot be written
    /// is an error.
    pub fn write(&mut self, o: &TrackOutput) -> Result<(), String> {
        match self {
            Sink::Tum { path, out } => {
                if let (
                    Some(pose),
                    TrackStatus::Tracking | TrackStatus::Relocalizing | TrackStatus::Coasting,
                ) = (&o.pose, o.status)
                {
                    let line = crate::data::tum::format_line(&crate::data::tum::Stamped {
                        timestamp: o.timestamp,
                        pose: *pose,
                    });
                    writeln!(out, "{line}").map_err(|e| io_error(path, e))?;
                }
                Ok(())
            }
            Sink::JsonlStdout(s) => {
                let mut lock = s.lock();
                writeln!(lock, "{}", json_line(o)).map_err(|e| format!("stdout: {e}"))
            }
            Sink::JsonlSocket {
                listener, clients, ..
            } => {
                while let Ok(Some(c)) = listener.accept() {
                    clients.push(c);
                }
                let line = json_line(o) + "\n";
                clients.retain_mut(|c| c.write_all(line.as_bytes()).is_ok());
                Ok(())
            }
            Sink::Channel(tx) => tx
                .send(o.clone())
                .map_err(|_| "the output channel's receiver is gone".to_string()),
        }
    }

    pub fn flush(&mut self) -> Result<(), String> {
        match self {
            Sink::Tum { path, out } => out.flush().map_err(|e| io_error(path, e)),
            Sink::JsonlStdout(s) => s.flush().map_err(|e| format!("stdout: {e}")),
            Sink::JsonlSocket { .. } | Sink::Channel(_) => Ok(()),
        }
    }

    /// The last flush; a socket sink's clients see the end of the stream (its socket file
    /// goes when the sink is dropped).
    pub fn close(&mut self) -> Result<(), String> {
        self.flush()?;
        if let Sink::JsonlSocket { clients, .. } = self {
            clients.clear();
        }
        Ok(())
    }
}

/// The JSON line of one output (the pose sink's protocol, docs/commands.md).
pub fn json_line(o: &TrackOutput) -> String {
    let (t, q) = match &o.pose {
        Some(p) => {
            let tr = p.0.translation();
            let r = p.0 .0.rotation;
            (Some([tr.x, tr.y, tr.z]), Some([r.i, r.j, r.k, r.w]))
        }
        None => (None, None),
    };
    let line = Line {
        seq: o.seq,
        timestamp: o.timestamp,
        status: o.status,
        reason: &o.reason,
        t,
        q,
        inliers: o.inliers,
        matches: o.matches,
        ncc: o.ncc.is_finite().then_some(o.ncc),
        iterations: o.iterations,
        position_spread_m: o.position_spread_m,
        covariance: o
            .covariance
            .map(|c| (0..36).map(|k| c[(k / 6, k % 6)]).collect()),
        level: o.level,
        renders: o.renders,
        keyframe: o.keyframe,
        latency_ms: o.latency_s * 1e3,
        live_ms: o.live_s * 1e3,
        deadline_missed: o.deadline_missed,
    };
    serde_json::to_string(&line).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scratch::ScratchDir;
    use std::io::BufRead;

    fn output(seq: u64, status: TrackStatus) -> TrackOutput {
        let mut o = TrackOutput::rejected(seq, 100.0 + seq as f64, String::new());
        o.status = status;
        o.pose = Some(crate::geom::CameraToWorld(crate::geom::Se3::identity()));
        o
    }

    #[test]
    fn tum_keeps_good_poses_and_the_socket_streams_every_line() {
        let dir = ScratchDir::new("sinks").unwrap();
        let (tum_path, sock) = (dir.join("est.tum"), dir.join("poses.sock"));
        let access = SocketAccess::default();
        let mut tum = Sink::open(&SinkSpec::Tum(tum_path.clone()), &access).unwrap();
        let mut socket = Sink::open(&SinkSpec::JsonlSocket(sock.clone()), &access).unwrap();
        let client = UnixStream::connect(&sock).unwrap();
        let statuses = [
            TrackStatus::Relocalizing,
            TrackStatus::Tracking,
            TrackStatus::Coasting,
            TrackStatus::Lost,
            TrackStatus::Rejected,
        ];
        for (i, s) in statuses.into_iter().enumerate() {
            let mut o = output(i as u64, s);
            if s == TrackStatus::Tracking {
                o.position_spread_m = Some([0.01, 0.02, 0.03]);
                o.covariance = Some(nalgebra::Matrix6::from_fn(|i, j| (i * 6 + j) as f64));
                o.renders = 1;
                o.keyframe = Some(crate::loc::keyframe::KeyframeUse {
                    id: 4,
                    distance_m: 1.5,
                    angle_deg: 0.25,
                });
            }
            tum.write(&o).unwrap();
            socket.write(&o).unwrap();
        }
        tum.close().unwrap();
        socket.close().unwrap();
        drop(socket);
        assert!(!sock.exists(), "dropping the sink removes its socket file");
        let poses = crate::data::tum::read(&tum_path).unwrap();
        assert_eq!(
            poses.len(),
            3,
            "coasted frames are in the trajectory, lost and rejected ones are not"
        );
        let lines: Vec<serde_json::Value> = std::io::BufReader::new(client)
            .lines()
            .map(|l| serde_json::from_str(&l.unwrap()).unwrap())
            .collect();
        assert_eq!(lines.len(), 5);
        assert_eq!(lines[2]["status"], "coasting");
        assert_eq!(lines[3]["status"], "lost");
        assert_eq!(lines[4]["seq"], 4);
        assert_eq!(lines[0]["q"][3], 1.0);
        assert_eq!(lines[1]["position_spread_m"][2], 0.03);
        assert!(lines[0].get("position_spread_m").is_none());
        // Row-major: entry 6 i + j is row i, column j.
        let cov = lines[1]["covariance"].as_array().unwrap();
        assert_eq!(cov.len(), 36);
        assert_eq!((cov[1].as_f64(), cov[6].as_f64()), (Some(1.0), Some(6.0)));
        assert!(lines[0].get("covariance").is_none());
        assert_eq!(lines[1]["renders"], 1);
        assert_eq!(lines[0]["renders"], 0);
        assert_eq!(lines[1]["keyframe"]["id"], 4);
        assert_eq!(lines[1]["keyframe"]["distance_m"], 1.5);
        assert!(lines[0].get("keyframe").is_none());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn sink_specs_parse_or_say_what_is_expected() {
        assert_eq!("jsonl:-".parse::<SinkSpec>(), Ok(SinkSpec::JsonlStdout));
        assert_eq!(
            "tum:a.tum".parse::<SinkSpec>(),
            Ok(SinkSpec::Tum("a.tum".into()))
        );
        let e = "csv:x".parse::<SinkSpec>().unwrap_err();
        assert!(e.contains("expected tum:<path>"), "{e}");
    }
}
