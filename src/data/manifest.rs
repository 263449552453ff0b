//! The dataset manifest (`gsreloc_dataset.toml` at a dataset root): which frames form the map
//! drive and the query drives. `tools/synth` writes it; commands take its ranges as defaults.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{read_text, DataError, DataResult};

pub const MANIFEST_FILE: &str = "gsreloc_dataset.toml";
pub const FORMAT: &str = "gsreloc-dataset-1";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Drive {
    /// Inclusive frame range `a-b`.
    pub frames: String,
    /// The drive's ground truth as a TUM file, relative to the root.
    pub tum: String,
    pub description: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub sequence: String,
    pub generator: String,
    /// `map`, `query` (the default query set), `query_opposite`, ...
    pub drives: BTreeMap<String, Drive>,
}

/// Parses `a-b` (inclusive) into a range.
pub fn parse_range(s: &str) -> Result<std::ops::RangeInclusive<u32>, String> {
    let (a, b) = s
        .split_once('-')
        .ok_or_else(|| format!("`{s}`: expected a frame range a-b"))?;
    let a: u32 = a
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: `{a}` is not a frame number"))?;
    let b: u32 = b
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: `{b}` is not a frame number"))?;
    if a > b {
        return Err(format!("`{s}`: the range is empty"));
    }
    Ok(a..=b)
}

impl Manifest {
    pub fn read(root: &Path) -> DataResult<Manifest> {
        let path = root.join(MANIFEST_FILE);
        let m: Manifest = toml::from_str(&read_text(&path)?)
            .map_err(|e| DataError::format(&path, e.to_string()))?;
        if m.format != FORMAT {
            return Err(DataError::format(
                &path,
                format!("format `{}`, expected `{FORMAT}`", m.format),
            ));
        }
        for (name, d) in &m.drives {
            parse_range(&d.frames)
                .map_err(|e| DataError::format(&path, format!("drive `{name}`: {e}")))?;
        }
        Ok(m)
    }

    pub fn write(&self, root: &Path) -> DataResult<()> {
        let path = root.join(MANIFEST_FILE);
        let text =
            toml::to_string_pretty(self).map_err(|e| DataError::format(&path, e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| DataError::io(&path, e))
    }

    pub fn range(&self, drive: &str) -> Option<std::ops::RangeInclusive<u32>> {
        self.drives
            .get(drive)
            .and_then(|d| parse_range(&d.frames).ok())
    }
}
