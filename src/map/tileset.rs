//! The tile-set format (`maptiles/<name>/`), little-endian and fixed-width so that the
//! reader casts memory-mapped bytes without copying:
//!
//! ```text
//! manifest.toml   format, version, voxel and region sizes, bounds, counts, per-file sizes
//!                 and CRC-32s, source
//! regions.bin     32-byte header (b"GSRREG\0\0", version, count, region size, record size),
//!                 then RegionRecord x count, sorted by key: each region's voxels and
//!                 Gaussians, and the CRC of its voxel records
//! voxels.bin      32-byte header (b"GSRVOX\0\0", version, count, voxel size, record size),
//!                 then VoxelRecord x count, grouped by region, sorted by key within it
//! gaussians.bin   32-byte header (b"GSRGAU\0\0", version, count, record size),
//!                 then Gaussian (56 bytes) x count, grouped by region and voxel
//! road.bin        optional: 32-byte header (b"GSRROAD\0", version, cells, columns, rows),
//!                 then the road's height (f32, NaN where none) x cells, row-major in y;
//!                 the grid's origin and cell size are in the manifest's [road]
//! ```
//! Voxels are grouped into regions (`REGION_M` squares) so that a set of a whole city opens
//! in milliseconds: opening reads the manifest and the region index (its CRC), checks the
//! other files' headers and sizes, and reads no voxel and no Gaussian. A region's voxel
//! records are checked against the region's CRC the first time a query touches it, and
//! each voxel's Gaussians against the voxel's CRC when they are taken. `verify_all` reads
//! everything. Writing goes to a temporary folder whose
//! files are synced before it is renamed into place, so a crash never leaves a half map under
//! the real name.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use std::sync::OnceLock;

use super::grid::VoxelKey;
use super::road::RoadGrid;
use crate::splat::gaussian::GAUSSIAN_BYTES;
use crate::splat::Gaussian;

pub const FORMAT: &str = "gsreloc-tiles";
/// 2: voxels grouped into regions (1: one voxel table and a KD-tree built over it at open).
pub const VERSION: u32 = 2;
/// The edge of a region, metres: a 150 m submap touches 9-16 of them.
pub const REGION_M: f64 = 100.0;
const REGION_MAGIC: &[u8; 8] = b"GSRREG\0\0";
const REGION_FILE: &str = "regions.bin";
const VOXEL_MAGIC: &[u8; 8] = b"GSRVOX\0\0";
const GAUSS_MAGIC: &[u8; 8] = b"GSRGAU\0\0";
const ROAD_MAGIC: &[u8; 8] = b"GSRROAD\0";
const ROAD_FILE: &str = "road.bin";
const HEADER: usize = 32;

/// One voxel of the table. 32 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct VoxelRecord {
    /// `VoxelKey::hash`: sorts like (ix, iy).
    pub key: u64,
    pub centre: [f32; 2],
    /// First Gaussian of the voxel, counted from its region's first, and how many.
    pub first: u32,
    pub count: u32,
    /// CRC-32 of the voxel's Gaussian records.
    pub crc32: u32,
    pub pad: u32,
}

const _: () = assert!(std::mem::size_of::<VoxelRecord>() == 32);

/// One region of the index: a `REGION_M` square's voxels and Gaussians. 32 bytes.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct RegionRecord {
    /// `VoxelKey::hash` of the region's cell at `REGION_M`.
    pub key: u64,
    /// Its first Gaussian in gaussians.bin (64 bits: a city holds billions).
    pub first_gaussian: u64,
    /// Its first voxel in voxels.bin, and how many.
    pub first_voxel: u32,
    pub voxels: u32,
    pub gaussians: u32,
    /// CRC-32 of the region's voxel records.
    pub voxel_crc32: u32,
}

const _: () = assert!(std::mem::size_of::<RegionRecord>() == 32);

#[derive(Debug, thiserror::Error)]
pub enum TileSetError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {message}")]
    Format { path: String, message: String },
    #[error("{path}: checksum mismatch ({what}: expected {expected:08x}, found {found:08x}); the file is corrupted")]
    Checksum {
        path: String,
        what: String,
        expected: u32,
        found: u32,
    },
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> TileSetError {
    TileSetError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn format_err(path: &Path, message: impl Into<String>) -> TileSetError {
    TileSetError::Format {
        path: path.display().to_string(),
        message: message.into(),
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub name: String,
    pub bytes: u64,
    pub crc32: u32,
}

/// Where the map came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Source {
    pub dataset: String,
    pub sequence: String,
    pub frames: String,
    /// The camera of the drive (query images must match it).
    #[serde(default)]
    pub camera: Option<crate::geom::PinholeCamera>,
    /// The colour behind every Gaussian: the mean sky of the drive (renders are composited
    /// on it so that they compare with real images, sky included).
    #[serde(default)]
    pub background: Option<[f32; 3]>,
}

/// The sequence name `gsreloc-pack --rgbd` records: a hand-held RGB-D camera, not a car.
pub const HANDHELD_SEQUENCE: &str = "rgbd";

impl Source {
    /// Whether the map was built from a hand-held camera, which moves in all six degrees of
    /// freedom (a car's camera moves in x, y and the road's yaw).
    pub fn is_handheld(&self) -> bool {
        self.sequence == HANDHELD_SEQUENCE
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub voxel_size: f64,
    /// The regions' edge and their index (a set of version 1 has neither).
    #[serde(default)]
    pub region_size: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub region_file: Option<FileEntry>,
    pub bounds_min: [f64; 3],
    pub bounds_max: [f64; 3],
    #[serde(default)]
    pub regions: u64,
    pub voxels: u64,
    pub gaussians: u64,
    pub voxel_file: FileEntry,
    pub gaussian_file: FileEntry,
    pub source: Source,
    /// The road's height grid, when the map has one (maps baked before it have none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub road: Option<RoadEntry>,
}

/// Where `road.bin` is and the grid it holds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoadEntry {
    pub file: FileEntry,
    /// World x, y of the first cell's corner, metres.
    pub origin: [f64; 2],
    pub cell: f64,
    pub columns: u32,
    pub rows: u32,
}

fn header(magic: &[u8; 8], count: u32, a: u32, b: u32) -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    h[..8].copy_from_slice(magic);
    h[8..12].copy_from_slice(&VERSION.to_le_bytes());
    h[12..16].copy_from_slice(&count.to_le_bytes());
    h[16..20].copy_from_slice(&a.to_le_bytes());
    h[20..24].copy_from_slice(&b.to_le_bytes());
    h
}

fn write_synced(path: &Path, parts: &[&[u8]]) -> Result<(u64, u32), TileSetError> {
    let mut f = std::fs::File::create(path).map_err(|e| io_err(path, e))?;
    let mut crc = crc32fast::Hasher::new();
    let mut bytes = 0u64;
    for p in parts {
        f.write_all(p).map_err(|e| io_err(path, e))?;
        crc.update(p);
        bytes += p.len() as u64;
    }
    f.sync_all().map_err(|e| io_err(path, e))?;
    Ok((bytes, crc.finalize()))
}

/// Writes `gaussians` as a tile set at `dir`, replacing what was there only once the new set
/// is complete on disk.
pub fn write_tileset(
    dir: &Path,
    gaussians: &[Gaussian],
    voxel_size: f64,
    source: Source,
) -> Result<Manifest, TileSetError> {
    stage_tileset(dir, gaussians, voxel_size, source)?.commit()
}

/// A tile set written in full to a hidden folder beside its destination, not yet in place:
/// what else belongs to it (its road, its signature) is added to [`Staged::path`] before
/// [`Staged::commit`] puts it all in place in one rename. Dropped uncommitted (an error on
/// the way), the folder is removed and the destination is as it was.
pub struct Staged {
    tmp: PathBuf,
    dir: PathBuf,
    name: String,
    committed: bool,
}

impl Staged {
    /// A staged copy of the set at `dir`, to add a file to before it replaces the set: its
    /// files hard-linked (copied where links cannot be made). Every writer here writes a new
    /// file and renames it, so nothing written to the copy reaches the set in place.
    pub fn copy_of(dir: &Path) -> Result<Staged, TileSetError> {
        let staged = Staged::empty_beside(dir)?;
        for e in std::fs::read_dir(dir).map_err(|e| io_err(dir, e))? {
            let e = e.map_err(|e| io_err(dir, e))?;
            let to = staged.tmp.join(e.file_name());
            if std::fs::hard_link(e.path(), &to).is_err() {
                std::fs::copy(e.path(), &to).map_err(|err| io_err(&e.path(), err))?;
            }
        }
        Ok(staged)
    }

    /// A new hidden folder beside `dir` (`.NAME.tmp-PID`), after removing those that killed
    /// bakes left.
    fn empty_beside(dir: &Path) -> Result<Staged, TileSetError> {
        let name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "tiles".into());
        let tmp = dir.with_file_name(format!(".{name}.tmp-{}", std::process::id()));
        let parent = tmp.parent().filter(|p| !p.as_os_str().is_empty());
        remove_stale_stages(parent.unwrap_or(Path::new(".")), &name);
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
        // From here an error removes the folder (the drop).
        Ok(Staged {
            tmp,
            dir: dir.to_path_buf(),
            name,
            committed: false,
        })
    }

    /// The staged set's folder, to add files to.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Puts the staged set in place of the destination (atomically where the file system
    /// can exchange two folders), and returns its manifest as it is now.
    pub fn commit(mut self) -> Result<Manifest, TileSetError> {
        let manifest = read_manifest(&self.tmp.join("manifest.toml"))?;
        if let Ok(d) = std::fs::File::open(&self.tmp) {
            let _ = d.sync_all();
        }
        swap_in(&self.tmp, &self.dir, &self.name)?;
        self.committed = true;
        Ok(manifest)
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// The hidden folders that bakes of `name` killed before they finished left beside it
/// (`.NAME.tmp-PID` of a process that is gone): removed, as no one will finish them. A
/// `.NAME.old-PID` (the fallback swap killed between its two renames) is left alone: it may
/// be the only copy of the map.
fn remove_stale_stages(parent: &Path, name: &str) {
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    let prefix = format!(".{name}.tmp-");
    let pid_of = |n: &str| n.strip_prefix(&prefix).and_then(|p| p.parse::<i32>().ok());
    for e in entries.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(pid_of) else {
            continue;
        };
        // SAFETY: kill(2) with signal 0 sends nothing; it only asks whether `pid` exists.
        let gone = unsafe { libc::kill(pid, 0) } != 0
            && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH);
        if gone {
            tracing::info!(
                "removing {}, left by a bake that was killed",
                e.path().display()
            );
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// Writes `gaussians` as a tile set into a hidden folder beside `dir` (see [`Staged`]).
pub fn stage_tileset(
    dir: &Path,
    gaussians: &[Gaussian],
    voxel_size: f64,
    source: Source,
) -> Result<Staged, TileSetError> {
    if !voxel_size.is_finite() || voxel_size <= 0.0 {
        return Err(format_err(
            dir,
            format!("voxel size {voxel_size}: expected a positive size"),
        ));
    }
    if gaussians.len() > u32::MAX as usize {
        return Err(format_err(dir, "more than 2^32 Gaussians"));
    }
    let (sorted, regions, records) = group(gaussians, voxel_size);
    let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
    for g in gaussians {
        for k in 0..3 {
            lo[k] = lo[k].min(g.mean[k] as f64);
            hi[k] = hi[k].max(g.mean[k] as f64);
        }
    }
    if gaussians.is_empty() {
        (lo, hi) = ([0.0; 3], [0.0; 3]);
    }
    let staged = Staged::empty_beside(dir)?;
    let tmp = staged.tmp.clone();
    let (rbytes, rcrc) = write_table(&tmp.join(REGION_FILE), REGION_MAGIC, &regions, REGION_M)?;
    let (vbytes, vcrc) = write_table(&tmp.join("voxels.bin"), VOXEL_MAGIC, &records, voxel_size)?;
    let gh = header(GAUSS_MAGIC, sorted.len() as u32, GAUSSIAN_BYTES as u32, 0);
    let (gbytes, gcrc) = write_synced(
        &tmp.join("gaussians.bin"),
        &[&gh, bytemuck::cast_slice(&sorted)],
    )?;
    let manifest = Manifest {
        format: FORMAT.into(),
        version: VERSION,
        voxel_size,
        region_size: REGION_M,
        region_file: Some(FileEntry {
            name: REGION_FILE.into(),
            bytes: rbytes,
            crc32: rcrc,
        }),
        bounds_min: lo,
        bounds_max: hi,
        regions: regions.len() as u64,
        voxels: records.len() as u64,
        gaussians: sorted.len() as u64,
        voxel_file: FileEntry {
            name: "voxels.bin".into(),
            bytes: vbytes,
            crc32: vcrc,
        },
        gaussian_file: FileEntry {
            name: "gaussians.bin".into(),
            bytes: gbytes,
            crc32: gcrc,
        },
        source,
        road: None,
    };
    let text = toml::to_string_pretty(&manifest).map_err(|e| format_err(&tmp, e.to_string()))?;
    write_synced(&tmp.join("manifest.toml"), &[text.as_bytes()])?;
    Ok(staged)
}

/// A table of 32-byte records under its header (count, the cell's size, the record's size),
/// synced: its bytes and CRC.
fn write_table<T: bytemuck::Pod>(
    path: &Path,
    magic: &[u8; 8],
    records: &[T],
    cell: f64,
) -> Result<(u64, u32), TileSetError> {
    let size = std::mem::size_of::<T>() as u32;
    let h = header(magic, records.len() as u32, (cell as f32).to_bits(), size);
    write_synced(path, &[&h, bytemuck::cast_slice(records)])
}

/// The Gaussians grouped by region, then by voxel (keys in order, Gaussians in their
/// original order within a voxel), with the region index and the voxel table.
fn group(
    gaussians: &[Gaussian],
    voxel_size: f64,
) -> (Vec<Gaussian>, Vec<RegionRecord>, Vec<VoxelRecord>) {
    let key = |g: &Gaussian, size: f64| VoxelKey::of(g.mean[0] as f64, g.mean[1] as f64, size);
    let mut order: Vec<(u64, u64, usize)> = gaussians
        .iter()
        .enumerate()
        .map(|(i, g)| (key(g, REGION_M).hash(), key(g, voxel_size).hash(), i))
        .collect();
    order.sort();
    let sorted: Vec<Gaussian> = order.iter().map(|&(_, _, i)| gaussians[i]).collect();
    let (mut regions, mut records): (Vec<RegionRecord>, Vec<VoxelRecord>) = (vec![], vec![]);
    for (pos, &(region, voxel, _)) in order.iter().enumerate() {
        if regions.last().is_none_or(|r| r.key != region) {
            regions.push(RegionRecord {
                key: region,
                first_gaussian: pos as u64,
                first_voxel: records.len() as u32,
                voxels: 0,
                gaussians: 0,
                voxel_crc32: 0,
            });
        }
        let Some(r) = regions.last_mut() else {
            unreachable!("a region was pushed above")
        };
        r.gaussians += 1;
        match records.last_mut() {
            Some(v) if v.key == voxel && r.voxels > 0 => v.count += 1,
            _ => {
                let c = VoxelKey::from_hash(voxel).centre(voxel_size);
                records.push(VoxelRecord {
                    key: voxel,
                    centre: [c[0] as f32, c[1] as f32],
                    first: (pos as u64 - r.first_gaussian) as u32,
                    count: 1,
                    crc32: 0,
                    pad: 0,
                });
                r.voxels += 1;
            }
        }
    }
    for r in &regions {
        let voxels = &mut records[r.first_voxel as usize..(r.first_voxel + r.voxels) as usize];
        for v in voxels.iter_mut() {
            let first = (r.first_gaussian + v.first as u64) as usize;
            v.crc32 = crc32fast::hash(bytemuck::cast_slice(
                &sorted[first..first + v.count as usize],
            ));
        }
    }
    for r in &mut regions {
        let voxels = &records[r.first_voxel as usize..(r.first_voxel + r.voxels) as usize];
        r.voxel_crc32 = crc32fast::hash(bytemuck::cast_slice(voxels));
    }
    (sorted, regions, records)
}

/// Puts the complete set at `tmp` in place of `dir`. Where an old set is there, the two are
/// exchanged in one atomic rename (Linux's RENAME_EXCHANGE), so a process killed at any
/// instant leaves the old set or the new one at `dir`, never neither; the old set, now at
/// `tmp`, is removed last. Where the file system cannot exchange, the old set moves aside
/// first (a kill between the two renames leaves it there, named `.NAME.old-PID`).
fn swap_in(tmp: &Path, dir: &Path, name: &str) -> Result<(), TileSetError> {
    if !dir.exists() {
        return std::fs::rename(tmp, dir).map_err(|e| io_err(dir, e));
    }
    match exchange(tmp, dir) {
        Ok(()) => {
            let _ = std::fs::remove_dir_all(tmp);
            Ok(())
        }
        Err(e) if matches!(e.raw_os_error(), Some(libc::EINVAL | libc::ENOSYS)) => {
            let old = dir.with_file_name(format!(".{name}.old-{}", std::process::id()));
            std::fs::rename(dir, &old).map_err(|e| io_err(dir, e))?;
            std::fs::rename(tmp, dir).map_err(|e| io_err(dir, e))?;
            let _ = std::fs::remove_dir_all(&old);
            Ok(())
        }
        Err(e) => Err(io_err(dir, e)),
    }
}

/// Exchanges two paths atomically (renameat2 with RENAME_EXCHANGE).
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            .map_err(|_| std::io::Error::from(std::io::ErrorKind::InvalidInput))
    };
    let (ca, cb) = (c(a)?, c(b)?);
    // SAFETY: both are NUL-terminated paths that live across the call; AT_FDCWD resolves
    // them relative to the working directory, as std's rename does.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    match rc {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error()),
    }
}

/// Adds `road` to the tile set at `dir` (replacing any road it had): `road.bin` is synced
/// first and the manifest naming it replaced by rename, so a crash leaves the map as it was
/// or with its road, never a manifest naming a half-written file.
pub fn write_road(dir: &Path, road: &RoadGrid) -> Result<Manifest, TileSetError> {
    let mpath = dir.join("manifest.toml");
    let mut manifest = read_manifest(&mpath)?;
    let (origin, cell, nx, ny, z) = road.parts();
    let too_big = || format_err(dir, format!("a road grid of {nx} x {ny} cells is too big"));
    let cells = u32::try_from(z.len()).map_err(|_| too_big())?;
    let (columns, rows) = (
        u32::try_from(nx).map_err(|_| too_big())?,
        u32::try_from(ny).map_err(|_| too_big())?,
    );
    let tmp_road = dir.join(format!(".{ROAD_FILE}.tmp-{}", std::process::id()));
    let h = header(ROAD_MAGIC, cells, columns, rows);
    let (bytes, crc32) = write_synced(&tmp_road, &[&h, bytemuck::cast_slice(z)])?;
    let road_path = dir.join(ROAD_FILE);
    std::fs::rename(&tmp_road, &road_path).map_err(|e| io_err(&road_path, e))?;
    manifest.road = Some(RoadEntry {
        file: FileEntry {
            name: ROAD_FILE.into(),
            bytes,
            crc32,
        },
        origin,
        cell,
        columns,
        rows,
    });
    let text = toml::to_string_pretty(&manifest).map_err(|e| format_err(&mpath, e.to_string()))?;
    let tmp_manifest = dir.join(format!(".manifest.toml.tmp-{}", std::process::id()));
    write_synced(&tmp_manifest, &[text.as_bytes()])?;
    std::fs::rename(&tmp_manifest, &mpath).map_err(|e| io_err(&mpath, e))?;
    Ok(manifest)
}

/// The manifest at `mpath` as it is, of any version.
fn parse_manifest(mpath: &Path) -> Result<Manifest, TileSetError> {
    let text = std::fs::read_to_string(mpath).map_err(|e| io_err(mpath, e))?;
    toml::from_str(&text).map_err(|e| format_err(mpath, e.to_string()))
}

fn read_manifest(mpath: &Path) -> Result<Manifest, TileSetError> {
    let manifest = parse_manifest(mpath)?;
    if manifest.format != FORMAT || manifest.version != VERSION {
        let how = if manifest.format == FORMAT && manifest.version < VERSION {
            format!(
                ": convert it with `gsreloc-pack convert --map {dir} --out {dir}` (its \
                 Gaussians kept as they are), or bake it again with gsreloc-pack",
                dir = mpath.parent().unwrap_or(Path::new(".")).display()
            )
        } else {
            String::new()
        };
        return Err(format_err(
            mpath,
            format!(
                "{} version {}, this build reads {FORMAT} version {VERSION}{how}",
                manifest.format, manifest.version
            ),
        ));
    }
    Ok(manifest)
}

/// A whole file's bytes against the CRC-32 its manifest records.
fn check_whole_file(path: &Path, bytes: &[u8], expected: u32) -> Result<(), TileSetError> {
    let found = crc32fast::hash(bytes);
    if found != expected {
        return Err(TileSetError::Checksum {
            path: path.display().to_string(),
            what: "whole file".into(),
            expected,
            found,
        });
    }
    Ok(())
}

/// The road grid the manifest names, checked against its header, size and CRC.
fn read_road(dir: &Path, entry: &RoadEntry) -> Result<RoadGrid, TileSetError> {
    read_road_of(dir, entry, VERSION)
}

/// [`read_road`] for a set of format version `version`.
fn read_road_of(dir: &Path, entry: &RoadEntry, version: u32) -> Result<RoadGrid, TileSetError> {
    let path = dir.join(&entry.file.name);
    let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    let cells = entry.columns as u64 * entry.rows as u64;
    check_header_of(&path, &bytes, (ROAD_MAGIC, version), 4, cells)?;
    let word = |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    if (word(16), word(20)) != (entry.columns, entry.rows) {
        return Err(format_err(
            &path,
            format!(
                "a grid of {} x {} cells, the manifest says {} x {}",
                word(16),
                word(20),
                entry.columns,
                entry.rows
            ),
        ));
    }
    check_whole_file(&path, &bytes, entry.file.crc32)?;
    let z: Vec<f32> = bytes[HEADER..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    RoadGrid::from_parts(
        entry.origin,
        entry.cell,
        entry.columns as usize,
        entry.rows as usize,
        z,
    )
    .ok_or_else(|| {
        format_err(
            &dir.join("manifest.toml"),
            format!(
                "[road]: origin {:?} and cell {} m: expected finite values and a positive cell",
                entry.origin, entry.cell
            ),
        )
    })
}

/// A set of format version 1, read whole for `gsreloc-pack convert`: its manifest, its
/// Gaussians (the file's header, size and CRC checked) and its road.
pub fn read_version_1(dir: &Path) -> Result<Version1, TileSetError> {
    let mpath = dir.join("manifest.toml");
    let manifest = parse_manifest(&mpath)?;
    if manifest.format != FORMAT || manifest.version != 1 {
        return Err(format_err(
            &mpath,
            format!(
                "{} version {}: not a set of {FORMAT} version 1",
                manifest.format, manifest.version
            ),
        ));
    }
    let gpath = dir.join(&manifest.gaussian_file.name);
    let bytes = std::fs::read(&gpath).map_err(|e| io_err(&gpath, e))?;
    let record = GAUSSIAN_BYTES as usize;
    check_header_of(&gpath, &bytes, (GAUSS_MAGIC, 1), record, manifest.gaussians)?;
    check_whole_file(&gpath, &bytes, manifest.gaussian_file.crc32)?;
    let gaussians = bytemuck::pod_collect_to_vec(&bytes[HEADER..]);
    let road = match &manifest.road {
        Some(entry) => Some(read_road_of(dir, entry, 1)?),
        None => None,
    };
    Ok(Version1 {
        manifest,
        gaussians,
        road,
    })
}

/// What a set of version 1 holds.
pub struct Version1 {
    pub manifest: Manifest,
    pub gaussians: Vec<Gaussian>,
    pub road: Option<RoadGrid>,
}

/// The region index the manifest names, checked: its header, size and CRC, the keys in
/// order, and its voxels and Gaussians contiguous and summing to the manifest's counts.
fn read_regions(dir: &Path, manifest: &Manifest) -> Result<Vec<RegionRecord>, TileSetError> {
    let mpath = dir.join("manifest.toml");
    let entry = manifest
        .region_file
        .as_ref()
        .ok_or_else(|| format_err(&mpath, "no [region_file]: not a set of this version"))?;
    let (region, voxel) = (manifest.region_size, manifest.voxel_size);
    if !(region.is_finite() && voxel > 0.0 && region >= voxel) {
        return Err(format_err(
            &mpath,
            format!(
                "region_size = {}: expected at least the voxel size {}",
                manifest.region_size, manifest.voxel_size
            ),
        ));
    }
    let path = dir.join(&entry.name);
    let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
    check_header(&path, &bytes, REGION_MAGIC, 32, manifest.regions)?;
    check_whole_file(&path, &bytes, entry.crc32)?;
    let regions: Vec<RegionRecord> = bytemuck::pod_collect_to_vec(&bytes[HEADER..]);
    let (mut voxels, mut gaussians) = (0u64, 0u64);
    for (i, r) in regions.iter().enumerate() {
        if i > 0 && regions[i - 1].key >= r.key {
            return Err(format_err(&path, format!("region {i} is out of key order")));
        }
        if r.first_voxel as u64 != voxels || r.first_gaussian != gaussians || r.voxels == 0 {
            return Err(format_err(
                &path,
                format!(
                    "region {i} starts at voxel {} and Gaussian {}, expected {voxels} and {gaussians}",
                    r.first_voxel, r.first_gaussian
                ),
            ));
        }
        voxels += r.voxels as u64;
        gaussians += r.gaussians as u64;
    }
    if (voxels, gaussians) != (manifest.voxels, manifest.gaussians) {
        return Err(format_err(
            &path,
            format!(
                "the regions cover {voxels} voxels and {gaussians} Gaussians, the manifest says {} and {}",
                manifest.voxels, manifest.gaussians
            ),
        ));
    }
    Ok(regions)
}

/// A region's voxel records against the region: their CRC, keys in order and in the
/// region's cell, Gaussians contiguous from the region's first and summing to its count.
fn check_region(r: &RegionRecord, voxels: &[VoxelRecord], m: &Manifest) -> Result<(), String> {
    let found = crc32fast::hash(bytemuck::cast_slice(voxels));
    if found != r.voxel_crc32 {
        return Err(format!(
            "checksum mismatch (its voxel records: expected {:08x}, found {found:08x}); the file is corrupted",
            r.voxel_crc32
        ));
    }
    let cell = VoxelKey::from_hash(r.key);
    let mut end = 0u64;
    for (k, v) in voxels.iter().enumerate() {
        if k > 0 && voxels[k - 1].key >= v.key {
            return Err(format!("voxel {k} is out of key order"));
        }
        let c = VoxelKey::of(v.centre[0] as f64, v.centre[1] as f64, m.region_size);
        let inside = VoxelKey::from_hash(v.key).centre(m.voxel_size);
        let near = (c.ix - cell.ix).abs() <= 1 && (c.iy - cell.iy).abs() <= 1;
        if !near || (inside[0] as f32, inside[1] as f32) != (v.centre[0], v.centre[1]) {
            return Err(format!("voxel {k} at {:?} is not of this region", v.centre));
        }
        if v.first as u64 != end || v.count == 0 {
            return Err(format!(
                "voxel {k} covers Gaussians {}..{}, expected to start at {end}",
                v.first,
                v.first as u64 + v.count as u64
            ));
        }
        end += v.count as u64;
    }
    if end != r.gaussians as u64 {
        return Err(format!(
            "its voxels cover {end} Gaussians, the region says {}",
            r.gaussians
        ));
    }
    Ok(())
}

/// An open tile set: the manifest, the region index, the mapped voxel table and Gaussian
/// file.
pub struct TileSet {
    pub dir: PathBuf,
    pub manifest: Manifest,
    /// In key order: a region is found by binary search, so nothing is built at open.
    regions: Vec<RegionRecord>,
    /// Whether each region's voxel records passed their checks, once it was first touched.
    region_checked: Vec<OnceLock<Result<(), String>>>,
    voxels: memmap2::Mmap,
    gaussians: memmap2::Mmap,
    /// The Gaussian file as opened: a read past the end of a mapping of a file truncated
    /// since is SIGBUS, so each gather first checks the file still holds what is mapped.
    gaussian_handle: std::fs::File,
    road: Option<RoadGrid>,
}

fn map_file(path: &Path) -> Result<memmap2::Mmap, TileSetError> {
    map_file_kept(path).map(|(_, m)| m)
}

/// The mapping and the open file under it (to see whether it shrinks).
fn map_file_kept(path: &Path) -> Result<(std::fs::File, memmap2::Mmap), TileSetError> {
    let f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    // SAFETY: the map is read-only and tile sets are replaced by rename, never rewritten in
    // place; a file truncated in place anyway is caught before each read of the Gaussians
    // (`TileSet::check_intact`) rather than read past its end.
    let m = unsafe { memmap2::Mmap::map(&f) }.map_err(|e| io_err(path, e))?;
    Ok((f, m))
}

fn check_header(
    path: &Path,
    bytes: &[u8],
    magic: &[u8; 8],
    record: usize,
    expected_count: u64,
) -> Result<(), TileSetError> {
    check_header_of(path, bytes, (magic, VERSION), record, expected_count)
}

/// [`check_header`] for a file of format version `version`.
fn check_header_of(
    path: &Path,
    bytes: &[u8],
    (magic, version): (&[u8; 8], u32),
    record: usize,
    expected_count: u64,
) -> Result<(), TileSetError> {
    if bytes.len() < HEADER || &bytes[..8] != magic {
        return Err(format_err(
            path,
            format!(
                "not a gsreloc tile file (expected magic {:?})",
                String::from_utf8_lossy(magic).trim_end_matches('\0')
            ),
        ));
    }
    let word = |o: usize| u32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]]);
    if word(8) != version {
        return Err(format_err(
            path,
            format!("format version {}, expected version {version}", word(8)),
        ));
    }
    let count = word(12) as u64;
    if count != expected_count {
        return Err(format_err(
            path,
            format!("holds {count} records, the manifest says {expected_count}"),
        ));
    }
    let want = HEADER as u64 + count * record as u64;
    if bytes.len() as u64 != want {
        return Err(format_err(
            path,
            format!(
                "{} bytes, expected {want} for {count} records (truncated or padded)",
                bytes.len()
            ),
        ));
    }
    Ok(())
}

impl TileSet {
    /// Opens a set: the manifest, the region index (its CRC and its sums), the headers and
    /// sizes of the voxel table and the Gaussian file, and the road. No voxel record and no
    /// Gaussian is read.
    pub fn open(dir: &Path) -> Result<TileSet, TileSetError> {
        let manifest = read_manifest(&dir.join("manifest.toml"))?;
        let road = match &manifest.road {
            Some(entry) => Some(read_road(dir, entry)?),
            None => None,
        };
        let regions = read_regions(dir, &manifest)?;
        let vpath = dir.join(&manifest.voxel_file.name);
        let voxels = map_file(&vpath)?;
        check_header(&vpath, &voxels, VOXEL_MAGIC, 32, manifest.voxels)?;
        let gpath = dir.join(&manifest.gaussian_file.name);
        let (gaussian_handle, gaussians) = map_file_kept(&gpath)?;
        check_header(
            &gpath,
            &gaussians,
            GAUSS_MAGIC,
            GAUSSIAN_BYTES as usize,
            manifest.gaussians,
        )?;
        let region_checked = (0..regions.len()).map(|_| OnceLock::new()).collect();
        Ok(TileSet {
            dir: dir.to_path_buf(),
            manifest,
            regions,
            region_checked,
            voxels,
            gaussians,
            gaussian_handle,
            road,
        })
    }

    /// The region index, in key order.
    pub fn regions(&self) -> &[RegionRecord] {
        &self.regions
    }

    /// Region `i`'s voxel records, checked the first time: their CRC, their keys (in order,
    /// within the region) and their Gaussians (contiguous, the region's count).
    fn region_voxels(&self, i: usize) -> Result<&[VoxelRecord], TileSetError> {
        let r = &self.regions[i];
        let voxels = &self.voxels()[r.first_voxel as usize..(r.first_voxel + r.voxels) as usize];
        let checked =
            self.region_checked[i].get_or_init(|| check_region(r, voxels, &self.manifest));
        checked.clone().map_err(|message| TileSetError::Format {
            path: self
                .dir
                .join(&self.manifest.voxel_file.name)
                .display()
                .to_string(),
            message: format!("region {i}: {message}"),
        })?;
        Ok(voxels)
    }

    /// The road's height grid baked with the map, if it has one.
    pub fn road(&self) -> Option<&RoadGrid> {
        self.road.as_ref()
    }

    /// The camera of the drive the map was built from (query images must match it).
    pub fn camera(&self) -> Result<crate::geom::PinholeCamera, TileSetError> {
        self.manifest.source.camera.ok_or_else(|| {
            format_err(
                &self.dir.join("manifest.toml"),
                "the map records no camera (rebake it with this gsreloc-pack)",
            )
        })
    }

    pub fn voxels(&self) -> &[VoxelRecord] {
        // Checked castable in `open`.
        bytemuck::cast_slice(&self.voxels[HEADER..])
    }

    fn all_gaussians(&self) -> &[Gaussian] {
        bytemuck::cast_slice(&self.gaussians[HEADER..])
    }

    fn gaussian_path(&self) -> String {
        self.dir
            .join(&self.manifest.gaussian_file.name)
            .display()
            .to_string()
    }

    /// Whether the Gaussian file still holds what is mapped: a read past the end of a mapping
    /// of a file truncated since is SIGBUS. A check, not a lock (a truncation right after it
    /// still is one); every reader of the Gaussians makes it once before it reads.
    pub fn check_intact(&self) -> Result<(), TileSetError> {
        let now = self.gaussian_handle.metadata().map(|m| m.len());
        if now
            .as_ref()
            .is_ok_and(|&len| len >= self.gaussians.len() as u64)
        {
            return Ok(());
        }
        Err(TileSetError::Format {
            path: self.gaussian_path(),
            message: format!(
                "the file was truncated under the reader ({} of the {} bytes mapped): it was \
                 rewritten in place instead of replaced by a rename",
                now.map_or_else(|e| e.to_string(), |l| l.to_string()),
                self.gaussians.len()
            ),
        })
    }

    /// The Gaussians of voxel `index`, straight from the mapped file, checked against the
    /// voxel's CRC (and the file against truncation).
    pub fn gaussians_of(&self, index: usize) -> Result<&[Gaussian], TileSetError> {
        self.check_intact()?;
        self.voxel_gaussians(index)
    }

    /// The Gaussians of each voxel of `indices`, in order, straight from the mapped file: the
    /// file checked against truncation once, each voxel against its CRC.
    pub fn gaussians_of_each(&self, indices: &[usize]) -> Result<Vec<&[Gaussian]>, TileSetError> {
        self.check_intact()?;
        indices.iter().map(|&i| self.voxel_gaussians(i)).collect()
    }

    /// One voxel's Gaussians, CRC-checked; the caller has checked the file is intact.
    fn voxel_gaussians(&self, index: usize) -> Result<&[Gaussian], TileSetError> {
        let no_voxel = || TileSetError::Format {
            path: self.gaussian_path(),
            message: format!("no voxel {index}"),
        };
        let v = self.voxels().get(index).ok_or_else(no_voxel)?;
        // The region whose voxels hold `index`: the last to start at or before it.
        let ri = self
            .regions
            .partition_point(|r| r.first_voxel as usize <= index)
            .checked_sub(1)
            .ok_or_else(no_voxel)?;
        self.region_voxels(ri)?;
        let first = (self.regions[ri].first_gaussian + v.first as u64) as usize;
        let range = &self.all_gaussians()[first..first + v.count as usize];
        let found = crc32fast::hash(bytemuck::cast_slice(range));
        if found != v.crc32 {
            return Err(TileSetError::Checksum {
                path: self.gaussian_path(),
                what: format!("voxel {index}"),
                expected: v.crc32,
                found,
            });
        }
        Ok(range)
    }

    /// Every Gaussian of the map, in voxel order, after checking every CRC: the start of a
    /// further training pass over a baked map.
    pub fn read_all(&self) -> Result<Vec<Gaussian>, TileSetError> {
        self.verify_all()?;
        Ok(self.all_gaussians().to_vec())
    }

    /// Voxels within `radius` of `(x, y)` (their centres), nearest first, with their
    /// distances: only the regions the circle's square overlaps are read (found by binary
    /// search in the region index).
    pub fn within(&self, x: f64, y: f64, radius: f64) -> Result<Vec<(usize, f64)>, TileSetError> {
        let mut hits = Vec::new();
        if !(radius >= 0.0 && x.is_finite() && y.is_finite()) {
            return Ok(hits);
        }
        for ri in self.regions_within(x, y, radius) {
            let first = self.regions[ri].first_voxel as usize;
            for (k, v) in self.region_voxels(ri)?.iter().enumerate() {
                let d = (v.centre[0] as f64 - x).hypot(v.centre[1] as f64 - y);
                if d <= radius {
                    hits.push((first + k, d));
                }
            }
        }
        hits.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        Ok(hits)
    }

    /// The regions the square around the circle of `radius` at `(x, y)` overlaps (a voxel
    /// may hang one voxel over its region's edge, so the square grows by a voxel).
    pub fn regions_within(&self, x: f64, y: f64, radius: f64) -> Vec<usize> {
        let (size, r) = (self.manifest.region_size, radius + self.manifest.voxel_size);
        let (lo, hi) = (
            VoxelKey::of(x - r, y - r, size),
            VoxelKey::of(x + r, y + r, size),
        );
        let cells = (hi.ix as i64 - lo.ix as i64 + 1) * (hi.iy as i64 - lo.iy as i64 + 1);
        if cells > self.regions.len() as i64 {
            // A square larger than the set: every region, in order, that lies in it.
            let inside =
                |k: VoxelKey| (lo.ix..=hi.ix).contains(&k.ix) && (lo.iy..=hi.iy).contains(&k.iy);
            return (0..self.regions.len())
                .filter(|&i| inside(VoxelKey::from_hash(self.regions[i].key)))
                .collect();
        }
        let mut out = Vec::new();
        for ix in lo.ix..=hi.ix {
            for iy in lo.iy..=hi.iy {
                let key = VoxelKey { ix, iy }.hash();
                if let Ok(ri) = self.regions.binary_search_by_key(&key, |r| r.key) {
                    out.push(ri);
                }
            }
        }
        out
    }

    /// Reads and checks everything: the voxel table's and the Gaussian file's CRCs, every
    /// region's and every voxel's.
    pub fn verify_all(&self) -> Result<(), TileSetError> {
        self.check_intact()?;
        let vpath = self.dir.join(&self.manifest.voxel_file.name);
        check_whole_file(&vpath, &self.voxels, self.manifest.voxel_file.crc32)?;
        let gpath = self.dir.join(&self.manifest.gaussian_file.name);
        let found = crc32fast::hash(&self.gaussians);
        if found != self.manifest.gaussian_file.crc32 {
            return Err(TileSetError::Checksum {
                path: gpath.display().to_string(),
                what: "whole file".into(),
                expected: self.manifest.gaussian_file.crc32,
                found,
            });
        }
        for i in 0..self.voxels().len() {
            self.voxel_gaussians(i)?;
        }
        Ok(())
    }
}

/// A file written as a stream: its bytes and CRC-32 counted as they go.
struct Stream {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    crc: crc32fast::Hasher,
    bytes: u64,
}

impl Stream {
    fn create(path: PathBuf) -> Result<Stream, TileSetError> {
        let f = std::fs::File::create(&path).map_err(|e| io_err(&path, e))?;
        Ok(Stream {
            out: std::io::BufWriter::with_capacity(1 << 22, f),
            path,
            crc: crc32fast::Hasher::new(),
            bytes: 0,
        })
    }

    fn write(&mut self, b: &[u8]) -> Result<(), TileSetError> {
        self.out.write_all(b).map_err(|e| io_err(&self.path, e))?;
        self.crc.update(b);
        self.bytes += b.len() as u64;
        Ok(())
    }

    /// Synced; its file entry.
    fn finish(self) -> Result<FileEntry, TileSetError> {
        let name = self
            .path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned());
        let f = self
            .out
            .into_inner()
            .map_err(|e| io_err(&self.path, e.error()))?;
        f.sync_all().map_err(|e| io_err(&self.path, e))?;
        Ok(FileEntry {
            name: name.unwrap_or_default(),
            bytes: self.bytes,
            crc32: self.crc.finalize(),
        })
    }
}

/// A tile set of `copies` copies of `base` laid on a grid of `columns` copies a row, each
/// `step` metres (whole regions) from the next: the scale test of a city's map without a
/// city. Each copy's Gaussians, voxels and regions are moved, so every key, offset and
/// checksum is the copy's own. It streams: memory holds one copy of the base.
/// `progress(copies done)` is called after each column of copies.
pub fn write_replicated(
    dir: &Path,
    base: &TileSet,
    (copies, columns): (usize, usize),
    step: [f64; 2],
    progress: &dyn Fn(usize),
) -> Result<Manifest, TileSetError> {
    base.verify_all()?;
    let m = &base.manifest;
    let whole = |metres: f64, unit: f64| {
        let n = metres / unit;
        (n.round() - n).abs() < 1e-9
    };
    if !(step
        .iter()
        .all(|&s| s > 0.0 && whole(s, m.region_size) && whole(s, m.voxel_size)))
    {
        return Err(format_err(
            dir,
            format!(
                "a step of {step:?} m: expected whole regions of {} m",
                m.region_size
            ),
        ));
    }
    let rows = copies.div_ceil(columns.max(1));
    let total = copies as u64 * m.gaussians;
    if total > u32::MAX as u64 || copies as u64 * m.voxels > u32::MAX as u64 {
        return Err(format_err(
            dir,
            format!("{copies} copies hold more than 2^32 records"),
        ));
    }
    let base_gaussians = base.all_gaussians();
    let base_voxels = base.voxels();
    // Copies one column apart never overlap (the step is at least the base's width), so the
    // key order is: column, then the base's region columns (its regions' ix), then the
    // copy's row, then the base's regions of that ix in their order.
    let mut by_ix: Vec<&[RegionRecord]> = Vec::new();
    for run in base
        .regions
        .chunk_by(|a, b| VoxelKey::from_hash(a.key).ix == VoxelKey::from_hash(b.key).ix)
    {
        by_ix.push(run);
    }
    let staged = Staged::empty_beside(dir)?;
    let tmp = staged.path().to_path_buf();
    let mut regions = Stream::create(tmp.join(REGION_FILE))?;
    let mut voxels = Stream::create(tmp.join("voxels.bin"))?;
    let mut gaussians = Stream::create(tmp.join("gaussians.bin"))?;
    let n_regions = copies as u64 * base.regions.len() as u64;
    regions.write(&header(
        REGION_MAGIC,
        n_regions as u32,
        (m.region_size as f32).to_bits(),
        32,
    ))?;
    let n_voxels = copies as u64 * m.voxels;
    voxels.write(&header(
        VOXEL_MAGIC,
        n_voxels as u32,
        (m.voxel_size as f32).to_bits(),
        32,
    ))?;
    gaussians.write(&header(GAUSS_MAGIC, total as u32, GAUSSIAN_BYTES as u32, 0))?;
    let (mut next_voxel, mut next_gaussian) = (0u64, 0u64);
    let (mut shifted_voxels, mut shifted) = (Vec::new(), Vec::new());
    let shift_key = |key: u64, units: [i64; 2]| {
        let k = VoxelKey::from_hash(key);
        VoxelKey {
            ix: (k.ix as i64 + units[0]) as i32,
            iy: (k.iy as i64 + units[1]) as i32,
        }
        .hash()
    };
    for col in 0..columns.min(copies) {
        for run in &by_ix {
            for row in (0..rows).filter(|r| r * columns + col < copies) {
                let d = [col as f64 * step[0], row as f64 * step[1]];
                let units =
                    |size: f64| [(d[0] / size).round() as i64, (d[1] / size).round() as i64];
                for r in run.iter() {
                    let vs =
                        &base_voxels[r.first_voxel as usize..(r.first_voxel + r.voxels) as usize];
                    let gs = &base_gaussians[r.first_gaussian as usize..][..r.gaussians as usize];
                    shifted.clear();
                    shifted.extend(gs.iter().map(|g| Gaussian {
                        mean: [
                            (g.mean[0] as f64 + d[0]) as f32,
                            (g.mean[1] as f64 + d[1]) as f32,
                            g.mean[2],
                        ],
                        ..*g
                    }));
                    shifted_voxels.clear();
                    shifted_voxels.extend(vs.iter().map(|v| {
                        let range = &shifted[v.first as usize..(v.first + v.count) as usize];
                        VoxelRecord {
                            key: shift_key(v.key, units(m.voxel_size)),
                            centre: [
                                (v.centre[0] as f64 + d[0]) as f32,
                                (v.centre[1] as f64 + d[1]) as f32,
                            ],
                            crc32: crc32fast::hash(bytemuck::cast_slice(range)),
                            ..*v
                        }
                    }));
                    let record = RegionRecord {
                        key: shift_key(r.key, units(m.region_size)),
                        first_gaussian: next_gaussian,
                        first_voxel: next_voxel as u32,
                        voxels: r.voxels,
                        gaussians: r.gaussians,
                        voxel_crc32: crc32fast::hash(bytemuck::cast_slice(&shifted_voxels)),
                    };
                    regions.write(bytemuck::bytes_of(&record))?;
                    voxels.write(bytemuck::cast_slice(&shifted_voxels))?;
                    gaussians.write(bytemuck::cast_slice(&shifted))?;
                    next_voxel += r.voxels as u64;
                    next_gaussian += r.gaussians as u64;
                }
            }
        }
        progress(((col + 1) * rows).min(copies));
    }
    let span = [
        (columns.min(copies) - 1) as f64 * step[0],
        (rows - 1) as f64 * step[1],
    ];
    let manifest = Manifest {
        format: FORMAT.into(),
        version: VERSION,
        voxel_size: m.voxel_size,
        region_size: m.region_size,
        region_file: Some(regions.finish()?),
        bounds_min: m.bounds_min,
        bounds_max: [
            m.bounds_max[0] + span[0],
            m.bounds_max[1] + span[1],
            m.bounds_max[2],
        ],
        regions: n_regions,
        voxels: n_voxels,
        gaussians: total,
        voxel_file: voxels.finish()?,
        gaussian_file: gaussians.finish()?,
        source: Source {
            dataset: format!("{copies} copies of {}", base.dir.display()),
            ..m.source.clone()
        },
        road: None,
    };
    let text = toml::to_string_pretty(&manifest).map_err(|e| format_err(&tmp, e.to_string()))?;
    write_synced(&tmp.join("manifest.toml"), &[text.as_bytes()])?;
    staged.commit()
}
