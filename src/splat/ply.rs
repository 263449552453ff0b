//! The standard 3DGS PLY (binary little-endian): x y z nx ny nz f_dc_0..2 f_rest_0..8
//! opacity scale_0..2 rot_0..3. Colour is spherical-harmonics band 0, `rgb = 0.5 + C0 · f_dc`,
//! and band 1 is `f_rest_*` as 3DGS orders it (each channel's coefficients together: r's,
//! then g's, then b's); opacity is the logit, scale the log, rot is w x y z. Extra float
//! properties are read past, so maps from other trainers open too; of a file with higher
//! bands (45 `f_rest_*` for band 3) band 1 is read and the rest dropped with a warning. A file
//! of band 0 alone has its colour clamped at 0, as 3DGS clamps the colour it blends (with
//! band 1 3DGS clamps the sum, which depends on the view, and this renderer does not clamp).

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use super::gaussian::{Gaussian, SH_FLOATS};
use crate::data::{DataError, DataResult};

/// The band-0 spherical-harmonics constant.
pub const SH_C0: f32 = 0.282_094_8;

const WRITTEN: [&str; 26] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "f_rest_0", "f_rest_1",
    "f_rest_2", "f_rest_3", "f_rest_4", "f_rest_5", "f_rest_6", "f_rest_7", "f_rest_8", "opacity",
    "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
];

/// `f_rest_*` index of band 1's coefficient `k` (0-2) of channel `ch` in a file with `per`
/// higher-band coefficients a channel (3 for band 1, 15 for band 3).
fn rest_index(k: usize, ch: usize, per: usize) -> usize {
    ch * per + k
}

pub fn write_ply(path: &Path, gaussians: &[Gaussian]) -> DataResult<()> {
    let io = |e: std::io::Error| DataError::io(path, e);
    let tmp = path.with_extension("ply.tmp");
    {
        let file = std::fs::File::create(&tmp).map_err(io)?;
        let mut w = std::io::BufWriter::new(file);
        let mut header = format!(
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\n",
            gaussians.len()
        );
        // A map without band 1 is written as band 0 alone, as 3DGS reads it (and clamps).
        let band1 = gaussians.iter().any(|g| g.sh != [0.0; SH_FLOATS]);
        let written = |p: &str| band1 || !p.starts_with("f_rest_");
        for p in WRITTEN.iter().filter(|p| written(p)) {
            header.push_str(&format!("property float {p}\n"));
        }
        header.push_str("end_header\n");
        w.write_all(header.as_bytes()).map_err(io)?;
        for g in gaussians {
            let dc = g.colour.map(|c| (c - 0.5) / SH_C0);
            let mut rest = [0.0f32; SH_FLOATS];
            for k in 0..3 {
                for ch in 0..3 {
                    rest[rest_index(k, ch, 3)] = g.sh[3 * k + ch];
                }
            }
            let values = [
                g.mean[0],
                g.mean[1],
                g.mean[2],
                0.0,
                0.0,
                0.0,
                dc[0],
                dc[1],
                dc[2],
                rest[0],
                rest[1],
                rest[2],
                rest[3],
                rest[4],
                rest[5],
                rest[6],
                rest[7],
                rest[8],
                g.opacity_logit,
                g.log_scale[0],
                g.log_scale[1],
                g.log_scale[2],
                g.rotation[0],
                g.rotation[1],
                g.rotation[2],
                g.rotation[3],
            ];
            for (v, _) in values
                .iter()
                .zip(WRITTEN.iter())
                .filter(|(_, p)| written(p))
            {
                w.write_all(&v.to_le_bytes()).map_err(io)?;
            }
        }
        w.flush().map_err(io)?;
        w.get_ref().sync_all().map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)
}

pub fn read_ply(path: &Path) -> DataResult<Vec<Gaussian>> {
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut r = BufReader::new(file);
    let bad = |m: String| DataError::format(path, m);
    let mut line = String::new();
    let mut next_line = |r: &mut BufReader<std::fs::File>| -> DataResult<String> {
        line.clear();
        let n = r.read_line(&mut line).map_err(|e| DataError::io(path, e))?;
        if n == 0 {
            return Err(DataError::format(path, "the header ends before end_header"));
        }
        Ok(line.trim_end().to_string())
    };
    if next_line(&mut r)? != "ply" {
        return Err(bad("not a PLY file (no `ply` magic)".into()));
    }
    let mut count: Option<usize> = None;
    let mut props: Vec<String> = Vec::new();
    let mut in_vertex = false;
    loop {
        let l = next_line(&mut r)?;
        let f: Vec<&str> = l.split_whitespace().collect();
        match f.as_slice() {
            ["end_header"] => break,
            ["format", fmt, _] if *fmt != "binary_little_endian" => {
                return Err(bad(format!(
                    "format {fmt}: only binary_little_endian is read"
                )))
            }
            ["element", "vertex", n] => {
                count = Some(
                    n.parse()
                        .map_err(|_| bad(format!("vertex count `{n}` is not a number")))?,
                );
                in_vertex = true;
            }
            ["element", ..] => in_vertex = false,
            ["property", ty, name] if in_vertex => {
                if *ty != "float" && *ty != "float32" {
                    return Err(bad(format!(
                        "property {name} is {ty}; only float properties are read"
                    )));
                }
                props.push(name.to_string());
            }
            _ => {}
        }
    }
    let count = count.ok_or_else(|| bad("no `element vertex` line".into()))?;
    let index = |name: &str| {
        props
            .iter()
            .position(|p| p == name)
            .ok_or_else(|| DataError::format(path, format!("no `{name}` property")))
    };
    let want = [
        "x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
        "rot_0", "rot_1", "rot_2", "rot_3",
    ];
    let idx: Vec<usize> = want.iter().map(|n| index(n)).collect::<DataResult<_>>()?;
    let rest = props.iter().filter(|p| p.starts_with("f_rest_")).count();
    if rest % 3 != 0 || (rest > 0 && rest < SH_FLOATS) {
        return Err(bad(format!(
            "{rest} f_rest_* properties: expected none or three per channel for each \
             coefficient of bands 1 and up (9 for band 1, 45 for band 3)"
        )));
    }
    let per = rest / 3;
    // Band 1's properties, where the file has them.
    let band1: Option<Vec<usize>> = if rest > 0 {
        let mut v = vec![0; SH_FLOATS];
        for k in 0..3 {
            for ch in 0..3 {
                v[3 * k + ch] = index(&format!("f_rest_{}", rest_index(k, ch, per)))?;
            }
        }
        Some(v)
    } else {
        None
    };
    if rest > SH_FLOATS {
        tracing::warn!(
            "{}: {} of its {rest} f_rest_* properties (spherical-harmonics bands 2 and up) \
             are ignored: this renderer draws bands 0 and 1",
            path.display(),
            rest - SH_FLOATS
        );
    }
    let stride = props.len() * 4;
    // The header's count is believed only as far as the file's size bears it out.
    let len = r
        .get_ref()
        .metadata()
        .map_err(|e| DataError::io(path, e))?
        .len();
    let body = (count as u64).saturating_mul(stride as u64);
    if body > len {
        return Err(bad(format!(
            "the header declares {count} vertices of {stride} bytes; the file has {len} bytes"
        )));
    }
    let mut bytes = vec![0u8; body as usize];
    r.read_exact(&mut bytes).map_err(|_| {
        bad(format!(
            "the file holds fewer than the {count} vertices its header declares"
        ))
    })?;
    let mut out = Vec::with_capacity(count);
    for v in bytes.chunks_exact(stride) {
        let f = |i: usize| f32::from_le_bytes([v[4 * i], v[4 * i + 1], v[4 * i + 2], v[4 * i + 3]]);
        let g = |k: usize| f(idx[k]);
        let base = [3, 4, 5].map(|k| 0.5 + SH_C0 * g(k));
        let (colour, sh) = match &band1 {
            Some(b) => (base, std::array::from_fn(|i| f(b[i]))),
            None => (base.map(|c| c.max(0.0)), [0.0; SH_FLOATS]),
        };
        out.push(Gaussian {
            mean: [g(0), g(1), g(2)],
            colour,
            opacity_logit: g(6),
            log_scale: [g(7), g(8), g(9)],
            rotation: [g(10), g(11), g(12), g(13)],
            sh,
        });
    }
    Ok(out)
}
