//! The standard 3DGS PLY (binary little-endian): x y z nx ny nz f_dc_0..2 opacity
//! scale_0..2 rot_0..3. Colour is spherical-harmonics band 0, `rgb = max(0, 0.5 + C0 · f_dc)`
//! (3DGS clamps a Gaussian's colour at 0 before blending); opacity is the logit, scale the
//! log, rot is w x y z. Extra float properties are read past, so maps from other trainers
//! open too; higher SH bands (f_rest_*) are dropped with a warning: this renderer draws
//! band 0 only.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;

use super::gaussian::Gaussian;
use crate::data::{DataError, DataResult};

/// The band-0 spherical-harmonics constant.
pub const SH_C0: f32 = 0.282_094_8;

const WRITTEN: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
    "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
];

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
        for p in WRITTEN {
            header.push_str(&format!("property float {p}\n"));
        }
        header.push_str("end_header\n");
        w.write_all(header.as_bytes()).map_err(io)?;
        for g in gaussians {
            let dc = g.colour.map(|c| (c - 0.5) / SH_C0);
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
                g.opacity_logit,
                g.log_scale[0],
                g.log_scale[1],
                g.log_scale[2],
                g.rotation[0],
                g.rotation[1],
                g.rotation[2],
                g.rotation[3],
            ];
            for v in values {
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
    if rest > 0 {
        tracing::warn!(
            "{}: {rest} f_rest_* properties (view-dependent colour) are ignored: this \
             renderer draws spherical-harmonics band 0 only",
            path.display()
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
        out.push(Gaussian {
            mean: [g(0), g(1), g(2)],
            colour: [3, 4, 5].map(|k| (0.5 + SH_C0 * g(k)).max(0.0)),
            opacity_logit: g(6),
            log_scale: [g(7), g(8), g(9)],
            rotation: [g(10), g(11), g(12), g(13)],
        });
    }
    Ok(out)
}
