//! Where poses go: a TUM trajectory file (what evo reads: only frames with a pose that the
//! tracker stands behind) and JSON lines (every frame, with its status and quality) on stdout
//! or on a UNIX socket that clients connect to.

use std::io::{BufWriter, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};

use serde::Serialize;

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
        path: PathBuf,
        listener: UnixListener,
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
    level: usize,
    latency_ms: f64,
    deadline_missed: bool,
}

fn io_error(path: &Path, e: std::io::Error) -> String {
    format!("{}: {e}", path.display())
}

impl Sink {
    pub fn open(spec: &SinkSpec) -> Result<Sink, String> {
        Ok(match spec {
            SinkSpec::Tum(path) => {
                let f = std::fs::File::create(path).map_err(|e| io_error(path, e))?;
                let mut out = BufWriter::new(f);
                writeln!(
                    out,
                    "# timestamp tx ty tz qx qy qz qw (camera-to-world, metres)"
                )
                .map_err(|e| io_error(path, e))?;
                Sink::Tum {
                    path: path.clone(),
                    out,
                }
            }
            SinkSpec::JsonlStdout => Sink::JsonlStdout(std::io::stdout()),
            SinkSpec::JsonlSocket(path) => {
                // A socket file left by an earlier run would make bind fail.
                if path.exists() {
                    std::fs::remove_file(path).map_err(|e| io_error(path, e))?;
                }
                let listener = UnixListener::bind(path).map_err(|e| io_error(path, e))?;
                listener
                    .set_nonblocking(true)
                    .map_err(|e| io_error(path, e))?;
                Sink::JsonlSocket {
                    path: path.clone(),
                    listener,
                    clients: Vec::new(),
                }
            }
        })
    }

    /// Writes one output. A client that went away is dropped; a file that cannot be written
    /// is an error.
    pub fn write(&mut self, o: &TrackOutput) -> Result<(), String> {
        match self {
            Sink::Tum { path, out } => {
                if let (Some(pose), TrackStatus::Tracking | TrackStatus::Relocalizing) =
                    (&o.pose, o.status)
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
                while let Ok((c, _)) = listener.accept() {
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

    /// The last flush; a socket sink also removes its socket file.
    pub fn close(&mut self) -> Result<(), String> {
        self.flush()?;
        if let Sink::JsonlSocket { path, .. } = self {
            let _ = std::fs::remove_file(&*path);
        }
        Ok(())
    }
}

fn json_line(o: &TrackOutput) -> String {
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
        level: o.level,
        latency_ms: o.latency_s * 1e3,
        deadline_missed: o.deadline_missed,
    };
    serde_json::to_string(&line).unwrap_or_else(|e| format!("{{\"error\":\"{e}\"}}"))
}
