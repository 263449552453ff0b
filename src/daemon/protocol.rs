//! The frame stream of the `socket:` and `stdin` sources. Each frame is a 32-byte
//! little-endian header and its pixels:
//!
//! | offset | size | field                                                   |
//! |-------:|-----:|---------------------------------------------------------|
//! | 0      | 4    | magic `GSRF`                                            |
//! | 4      | 2    | version, 1                                              |
//! | 6      | 2    | pixel format: 0 RGB8, 1 BGR8, 2 GRAY8                   |
//! | 8      | 8    | timestamp, seconds (f64)                                |
//! | 16     | 4    | width (u32)                                             |
//! | 20     | 4    | height (u32)                                            |
//! | 24     | 4    | payload length in bytes (u32) = width·height·channels   |
//! | 28     | 4    | reserved, 0                                             |
//! | 32     | len  | pixels, row-major, top row first                        |
//!
//! A reader that meets a bad header skips to the next magic, so one corrupt frame costs that
//! frame and not the stream.

use std::io::Read;

pub const MAGIC: [u8; 4] = *b"GSRF";
pub const VERSION: u16 = 1;
pub const HEADER_BYTES: usize = 32;
/// Larger payloads are refused before anything is read into memory (16k x 8k RGB).
pub const MAX_PAYLOAD: u32 = 16384 * 8192 * 3;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Rgb8,
    Bgr8,
    Gray8,
}

impl PixelFormat {
    pub fn code(self) -> u16 {
        match self {
            PixelFormat::Rgb8 => 0,
            PixelFormat::Bgr8 => 1,
            PixelFormat::Gray8 => 2,
        }
    }

    pub fn from_code(c: u16) -> Option<PixelFormat> {
        match c {
            0 => Some(PixelFormat::Rgb8),
            1 => Some(PixelFormat::Bgr8),
            2 => Some(PixelFormat::Gray8),
            _ => None,
        }
    }

    pub fn channels(self) -> u32 {
        match self {
            PixelFormat::Gray8 => 1,
            _ => 3,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Header {
    pub timestamp: f64,
    pub width: u32,
    pub height: u32,
    pub format: PixelFormat,
    pub length: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    #[error("frame header: magic {got:02x?}, expected \"GSRF\" (skipped {skipped} bytes to the next frame)")]
    BadMagic { got: [u8; 4], skipped: usize },
    #[error("frame header: version {0}, this reader knows version {VERSION}")]
    Version(u16),
    #[error("frame header: pixel format {0}, expected 0 (RGB8), 1 (BGR8) or 2 (GRAY8)")]
    Format(u16),
    #[error("frame header: {width}x{height} {format:?} needs {expected} bytes, the header says {length}")]
    Length {
        width: u32,
        height: u32,
        format: PixelFormat,
        length: u32,
        expected: u64,
    },
    #[error("frame header: {width}x{height}; the map's camera expects {expected_width}x{expected_height} (its payload was skipped unread)")]
    Size {
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    #[error("frame header: timestamp {0} is not a finite number")]
    Timestamp(f64),
    #[error("the stream ended inside a frame ({got} of {want} bytes)")]
    Truncated { got: usize, want: usize },
    #[error("reading the stream: {0}")]
    Io(#[from] std::io::Error),
}

impl ProtocolError {
    /// Whether the stream can go on after this error (the next frame may be good).
    pub fn recoverable(&self) -> bool {
        !matches!(self, ProtocolError::Truncated { .. } | ProtocolError::Io(_))
    }
}

pub fn encode_header(h: &Header) -> [u8; HEADER_BYTES] {
    let mut b = [0u8; HEADER_BYTES];
    b[0..4].copy_from_slice(&MAGIC);
    b[4..6].copy_from_slice(&VERSION.to_le_bytes());
    b[6..8].copy_from_slice(&h.format.code().to_le_bytes());
    b[8..16].copy_from_slice(&h.timestamp.to_le_bytes());
    b[16..20].copy_from_slice(&h.width.to_le_bytes());
    b[20..24].copy_from_slice(&h.height.to_le_bytes());
    b[24..28].copy_from_slice(&h.length.to_le_bytes());
    b
}

/// A whole frame as bytes (for senders and tests).
pub fn encode_frame(
    timestamp: f64,
    width: u32,
    height: u32,
    format: PixelFormat,
    pixels: &[u8],
) -> Vec<u8> {
    let h = Header {
        timestamp,
        width,
        height,
        format,
        length: pixels.len() as u32,
    };
    let mut out = encode_header(&h).to_vec();
    out.extend_from_slice(pixels);
    out
}

/// Reads into `buf` until it is full; how many bytes came before the end of the stream.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

fn check_header(
    version: u16,
    format_code: u16,
    width: u32,
    height: u32,
    length: u32,
) -> Result<PixelFormat, ProtocolError> {
    if version != VERSION {
        return Err(ProtocolError::Version(version));
    }
    let format = PixelFormat::from_code(format_code).ok_or(ProtocolError::Format(format_code))?;
    // u32 x u32 x 3 can overflow u64 (found by tests/fuzz.rs): saturate, which no length
    // matches.
    let expected = (width as u64 * height as u64).saturating_mul(format.channels() as u64);
    if expected != length as u64 || length > MAX_PAYLOAD || length == 0 {
        return Err(ProtocolError::Length {
            width,
            height,
            format,
            length,
            expected,
        });
    }
    Ok(format)
}

/// Reads frames from a byte stream into reused buffers.
pub struct FrameReader<R> {
    inner: R,
    /// A resync stopped right after a magic: the next header starts there.
    pending_magic: bool,
    /// The only frame size taken: another is skipped before any of its payload is kept.
    expect: Option<(u32, u32)>,
}

/// Bytes skipped per read when a payload is thrown away: memory per connection stays
/// bounded whatever a header claims.
const SKIP_CHUNK: usize = 64 << 10;

impl<R: Read> FrameReader<R> {
    pub fn new(inner: R) -> Self {
        FrameReader {
            inner,
            pending_magic: false,
            expect: None,
        }
    }

    /// Takes only `width` x `height` frames from now on.
    pub fn expect_size(&mut self, width: u32, height: u32) {
        self.expect = Some((width, height));
    }

    /// Reads and drops `n` bytes, a bounded chunk at a time; returns how many there were.
    fn skip(&mut self, n: usize) -> std::io::Result<usize> {
        let mut chunk = vec![0u8; SKIP_CHUNK.min(n)];
        let mut done = 0;
        while done < n {
            let want = (n - done).min(chunk.len());
            let got = read_full(&mut self.inner, &mut chunk[..want])?;
            done += got;
            if got < want {
                break;
            }
        }
        Ok(done)
    }

    pub fn into_inner(self) -> R {
        self.inner
    }

    /// The next frame's header, its pixels in `payload` (resized, so reused across frames
    /// without allocating once it is large enough). `Ok(None)` at a clean end of stream.
    /// A bad header is an error after which the next call starts at the next magic.
    pub fn next(&mut self, payload: &mut Vec<u8>) -> Result<Option<Header>, ProtocolError> {
        let mut head = [0u8; HEADER_BYTES];
        let got = if self.pending_magic {
            self.pending_magic = false;
            head[..4].copy_from_slice(&MAGIC);
            4
        } else {
            read_full(&mut self.inner, &mut head[..4])?
        };
        if got == 0 {
            return Ok(None);
        }
        if got < 4 {
            return Err(ProtocolError::Truncated {
                got,
                want: HEADER_BYTES,
            });
        }
        if head[0..4] != MAGIC {
            let got_magic = [head[0], head[1], head[2], head[3]];
            let skipped = self.resync(&mut head)?;
            return Err(ProtocolError::BadMagic {
                got: got_magic,
                skipped,
            });
        }
        let got = read_full(&mut self.inner, &mut head[4..])?;
        if got < HEADER_BYTES - 4 {
            return Err(ProtocolError::Truncated {
                got: got + 4,
                want: HEADER_BYTES,
            });
        }
        let u16_at = |o: usize| u16::from_le_bytes([head[o], head[o + 1]]);
        let u32_at = |o: usize| u32::from_le_bytes(head[o..o + 4].try_into().unwrap_or([0; 4]));
        let version = u16_at(4);
        let format_code = u16_at(6);
        let timestamp = f64::from_le_bytes(head[8..16].try_into().unwrap_or([0; 8]));
        let (width, height, length) = (u32_at(16), u32_at(20), u32_at(24));
        let checked = check_header(version, format_code, width, height, length);
        let checked = checked.and_then(|format| match self.expect {
            Some((w, h)) if (w, h) != (width, height) => Err(ProtocolError::Size {
                width,
                height,
                expected_width: w,
                expected_height: h,
            }),
            _ => Ok(format),
        });
        let format = match checked {
            Ok(f) => f,
            Err(e) => {
                // The header's length is believable: skip that payload (never holding it) so
                // that the next call starts at the next frame instead of resyncing through
                // pixels.
                if length <= MAX_PAYLOAD {
                    self.skip(length as usize)?;
                }
                return Err(e);
            }
        };
        payload.resize(length as usize, 0);
        let got = read_full(&mut self.inner, payload)?;
        if got < length as usize {
            return Err(ProtocolError::Truncated {
                got: HEADER_BYTES + got,
                want: HEADER_BYTES + length as usize,
            });
        }
        if !timestamp.is_finite() {
            return Err(ProtocolError::Timestamp(timestamp));
        }
        Ok(Some(Header {
            timestamp,
            width,
            height,
            format,
            length,
        }))
    }

    /// Skips bytes until the stream sits just before a magic; `head` starts with the four
    /// bytes already read. Returns how many bytes were skipped.
    fn resync(&mut self, head: &mut [u8; HEADER_BYTES]) -> Result<usize, ProtocolError> {
        let mut window = [head[0], head[1], head[2], head[3]];
        let mut skipped = 0;
        loop {
            window.rotate_left(1);
            skipped += 1;
            let mut one = [0u8; 1];
            if read_full(&mut self.inner, &mut one)? == 0 {
                return Ok(skipped + 3);
            }
            window[3] = one[0];
            if window == MAGIC {
                self.pending_magic = true;
                return Ok(skipped);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(t: f64, w: u32, h: u32) -> Vec<u8> {
        let px: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        encode_frame(t, w, h, PixelFormat::Rgb8, &px)
    }

    #[test]
    fn frames_round_trip_and_the_stream_ends_cleanly() {
        let mut bytes = frame(1.5, 4, 2);
        bytes.extend(frame(1.6, 3, 3));
        let mut r = FrameReader::new(&bytes[..]);
        let mut px = Vec::new();
        let a = r.next(&mut px).unwrap().unwrap();
        assert_eq!((a.timestamp, a.width, a.height, px.len()), (1.5, 4, 2, 24));
        assert_eq!(px[23], 23);
        let b = r.next(&mut px).unwrap().unwrap();
        assert_eq!((b.width, b.height, px.len()), (3, 3, 27));
        assert!(r.next(&mut px).unwrap().is_none());
    }

    #[test]
    fn garbage_between_frames_costs_only_itself() {
        let mut bytes = frame(1.0, 2, 2);
        bytes.extend_from_slice(b"noise!GS");
        bytes.extend(frame(2.0, 2, 2));
        let mut r = FrameReader::new(&bytes[..]);
        let mut px = Vec::new();
        assert_eq!(r.next(&mut px).unwrap().unwrap().timestamp, 1.0);
        let e = r.next(&mut px).unwrap_err();
        assert!(
            matches!(e, ProtocolError::BadMagic { skipped: 8, .. }),
            "{e}"
        );
        assert!(e.recoverable());
        assert_eq!(r.next(&mut px).unwrap().unwrap().timestamp, 2.0);
    }

    /// Reads a header, then counts the bytes it is given without keeping them.
    struct Counting {
        head: Vec<u8>,
        left: usize,
        served: usize,
    }

    impl Read for Counting {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            if !self.head.is_empty() {
                let n = buf.len().min(self.head.len());
                buf[..n].copy_from_slice(&self.head[..n]);
                self.head.drain(..n);
                return Ok(n);
            }
            let n = buf.len().min(self.left);
            buf[..n].fill(7);
            self.left -= n;
            self.served += n;
            Ok(n)
        }
    }

    #[test]
    fn a_frame_of_another_size_is_skipped_without_holding_its_payload() {
        let (w, h) = (16384u32, 8192u32);
        let header = encode_header(&Header {
            timestamp: 1.0,
            width: w,
            height: h,
            format: PixelFormat::Rgb8,
            length: w * h * 3,
        });
        let mut src = Counting {
            head: header.to_vec(),
            left: (w * h * 3) as usize,
            served: 0,
        };
        let mut r = FrameReader::new(&mut src);
        r.expect_size(1408, 376);
        let mut px = Vec::new();
        let e = r.next(&mut px).unwrap_err();
        assert!(
            e.to_string()
                .contains("16384x8192; the map's camera expects 1408x376"),
            "{e}"
        );
        assert!(e.recoverable());
        assert!(
            px.capacity() == 0,
            "the payload buffer grew to {}",
            px.capacity()
        );
        assert!(
            r.next(&mut px).unwrap().is_none(),
            "the whole payload was skipped"
        );
        let _ = r.into_inner();
        assert_eq!(src.served, (w * h * 3) as usize);
    }

    #[test]
    fn bad_headers_and_truncation_are_named() {
        let mut px = Vec::new();
        let mut wrong_len = frame(1.0, 2, 2);
        wrong_len[24] = 11;
        let e = FrameReader::new(&wrong_len[..]).next(&mut px).unwrap_err();
        assert!(
            e.to_string().contains("needs 12 bytes, the header says 11"),
            "{e}"
        );
        let mut version = frame(1.0, 2, 2);
        version[4] = 9;
        version.extend(frame(3.0, 2, 2));
        let mut r = FrameReader::new(&version[..]);
        assert!(matches!(r.next(&mut px), Err(ProtocolError::Version(9))));
        assert_eq!(
            r.next(&mut px).unwrap().unwrap().timestamp,
            3.0,
            "the next frame reads"
        );
        let cut = &frame(1.0, 4, 4)[..40];
        let e = FrameReader::new(cut).next(&mut px).unwrap_err();
        assert!(
            matches!(e, ProtocolError::Truncated { got: 40, want: 80 }),
            "{e}"
        );
        assert!(!e.recoverable());
    }
}
