//! Frame sources. `replay:<root>` plays a recorded drive at its timestamps (frames that
//! arrive while the tracker is busy are dropped, as on the vehicle) or, for evaluation,
//! waits for the tracker so that none is; `socket:<path>` listens on a UNIX socket for a
//! sender of the frame protocol (one at a time; after a disconnect it waits for the next);
//! `stdin` reads the same protocol from standard input.

use std::io::Read;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::protocol::{FrameReader, Header, PixelFormat, ProtocolError};
use super::unix::{Listener, SocketAccess};
use super::Ingest;
use crate::data::drive::Drive;

#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    Replay(PathBuf),
    Socket(PathBuf),
    Stdin,
}

impl std::str::FromStr for SourceSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.split_once(':') {
            Some(("replay", p)) if !p.is_empty() => Ok(SourceSpec::Replay(p.into())),
            Some(("socket", p)) if !p.is_empty() => Ok(SourceSpec::Socket(p.into())),
            None if s == "stdin" => Ok(SourceSpec::Stdin),
            _ => Err(format!(
                "source {s:?}: expected replay:<dataset root>, socket:<path> or stdin"
            )),
        }
    }
}

/// Copies a protocol payload into `dst` as RGB, reusing its buffer.
fn fill_rgb(dst: &mut crate::data::image::RgbImage, h: &Header, px: &[u8]) {
    dst.width = h.width;
    dst.height = h.height;
    dst.data.resize((h.width * h.height * 3) as usize, 0);
    match h.format {
        PixelFormat::Rgb8 => dst.data.copy_from_slice(px),
        PixelFormat::Bgr8 => {
            for (d, s) in dst.data.chunks_exact_mut(3).zip(px.chunks_exact(3)) {
                d.copy_from_slice(&[s[2], s[1], s[0]]);
            }
        }
        PixelFormat::Gray8 => {
            for (d, &g) in dst.data.chunks_exact_mut(3).zip(px) {
                d.copy_from_slice(&[g, g, g]);
            }
        }
    }
}

/// Reads frames until the stream ends or a stop; bad frames are rejected with a status line
/// and the stream goes on while it can. A stream that breaks (truncated, read error) ends
/// with its last frame rejected; that is the sender's failure, not the loop's.
pub fn read_stream<R: Read>(reader: &mut FrameReader<R>, ing: &Ingest) {
    if let Err(e) = read_frames(reader, ing) {
        tracing::warn!("the frame stream ended: {e}");
    }
}

fn read_frames<R: Read>(reader: &mut FrameReader<R>, ing: &Ingest) -> Result<(), ProtocolError> {
    let mut payload = Vec::new();
    let (w, h) = ing.expected_size();
    reader.expect_size(w, h);
    while !ing.should_stop() {
        match reader.next(&mut payload) {
            Ok(None) => return Ok(()),
            Ok(Some(h)) => {
                // A frame has arrived when its last byte has.
                let arrived = Instant::now();
                let seq = ing.next_seq();
                if !ing.size_fits(seq, h.timestamp, "the frame", h.width, h.height) {
                    continue;
                }
                let mut f = ing.buffer();
                f.seq = seq;
                f.timestamp = h.timestamp;
                f.arrived = arrived;
                fill_rgb(&mut f.image, &h, &payload);
                ing.push(f);
            }
            Err(e) => {
                let seq = ing.next_seq();
                ing.reject(seq, f64::NAN, e.to_string());
                if !e.recoverable() {
                    return Err(e);
                }
            }
        }
    }
    Ok(())
}

/// A sender that sends no byte for this long is dropped, inside a frame or between frames:
/// the socket serves one sender at a time, and a stalled one would hold it (a camera sends
/// many frames a second).
pub const SENDER_STALL: Duration = Duration::from_secs(5);

/// A connection whose reads wake up now and then to see whether the loop is stopping, and
/// that ends a sender that leaves a read waiting for [`SENDER_STALL`] (time the reader
/// spends handing frames over does not count).
struct Connection<'a> {
    stream: UnixStream,
    ing: &'a Ingest,
}

impl Read for Connection<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let waiting = Instant::now();
        loop {
            match self.stream.read(buf) {
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    if self.ing.should_stop() {
                        return Ok(0);
                    }
                    if waiting.elapsed() > SENDER_STALL {
                        return Err(std::io::Error::new(
                            std::io::ErrorKind::TimedOut,
                            format!(
                                "no byte from the sender for {} s: it is dropped",
                                SENDER_STALL.as_secs()
                            ),
                        ));
                    }
                }
                other => return other,
            }
        }
    }
}

/// Listens at `path` (made with `access`, see [`Listener::bind`]); serves one sender at a
/// time until a stop.
pub fn serve_socket(path: &Path, access: &SocketAccess, ing: &Ingest) -> Result<(), String> {
    let mut listener = Listener::bind(path, access)?;
    while !ing.should_stop() {
        let stream = match listener.accept() {
            Ok(Some(s)) => s,
            Ok(None) => {
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
            Err(e) => return Err(format!("{}: {e}", path.display())),
        };
        let setup = stream
            .set_nonblocking(false)
            .and_then(|_| stream.set_read_timeout(Some(Duration::from_millis(100))));
        if let Err(e) = setup {
            tracing::warn!("{}: a sender could not be set up: {e}", path.display());
            continue;
        }
        tracing::info!("{}: a sender connected", path.display());
        let mut reader = FrameReader::new(Connection { stream, ing });
        read_stream(&mut reader, ing);
        tracing::info!("{}: the sender disconnected", path.display());
    }
    Ok(())
}

pub fn read_stdin(ing: &Ingest) -> Result<(), String> {
    read_stream(&mut FrameReader::new(std::io::stdin().lock()), ing);
    Ok(())
}

/// Plays `frames` of `drive` at their recorded times (scaled by `speed`).
pub fn replay(
    drive: &Drive,
    frames: &[crate::data::drive::DriveFrame],
    speed: f64,
    ing: &Ingest,
) -> Result<(), String> {
    let start = Instant::now();
    let t0 = frames.first().map(|f| f.timestamp).unwrap_or(0.0);
    // A replay of a whole drive runs for hours on lavapipe: a log needs to see it move.
    let progress = crate::progress::Progress::new("replay: frames sent", frames.len() as u64);
    for f in frames {
        if ing.should_stop() {
            break;
        }
        progress.inc(1);
        let due = Duration::from_secs_f64(((f.timestamp - t0) / speed).max(0.0));
        if let Some(wait) = due.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
        let arrived = Instant::now();
        let seq = ing.next_seq();
        match drive.image(f.index) {
            Ok(img) => {
                let what = format!("frame {}", f.index);
                if !ing.size_fits(seq, f.timestamp, &what, img.width, img.height) {
                    continue;
                }
                // The decoder made a new image anyway: it takes the buffer's place.
                let mut buf = ing.buffer();
                buf.seq = seq;
                buf.timestamp = f.timestamp;
                buf.arrived = arrived;
                buf.image = img;
                ing.push(buf);
            }
            Err(e) => ing.reject(seq, f.timestamp, e.to_string()),
        }
    }
    progress.finish();
    Ok(())
}
